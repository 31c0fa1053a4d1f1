"""The documentation is tested: its command blocks run, its tables match the code and the results.

Every ``console``, ``bash``, ``sh`` or ``shell`` block in README.md and docs/*.md carries a marker
in an HTML comment on the line before its fence:

- ``<!-- runnable -->``: the block is run, in a temporary folder shared by the blocks of one page
  (in page order), with ``cq2l_ros/`` and ``config/`` linked in and the package's console scripts on
  ``PATH``. In a ``console`` block, ``$ `` lines are commands and the lines after one are its
  expected output: each must appear, in order, in what the command printed (stdout and stderr),
  ``…`` standing for any text. A ``bash`` block is run as one script. A command that fails fails
  the test.
- ``<!-- runnable; small: "A" -> "B"; ... -->``: the same, with the text ``A`` of the block
  replaced by ``B`` before it runs (a long example run at a small size).
- ``<!-- not runnable: REASON -->``: never run (a long job, a robot, several processes over DDS).

A block without a marker fails the test, so a new example is either run or said not to be.
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_LANGUAGES = ("console", "bash", "sh", "shell")
FENCE = re.compile(r"^```(\w*)")
MARKER = re.compile(r"^<!--\s*(runnable|not runnable)\b(.*?)-->\s*$")
SMALL = re.compile(r'small:\s*"(.*?)"\s*->\s*"(.*?)"')
#: The whole run of every runnable block must stay fast; one command's limit.
COMMAND_TIMEOUT = 120


@dataclass
class Block:
    page: Path
    line: int  # 1-based line of the opening fence
    language: str
    text: str
    marker: str  # "runnable", "not runnable" or ""
    options: str

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"

    def runnable_text(self) -> str:
        text = self.text
        for old, new in SMALL.findall(self.options):
            assert old in text, f"{self.where}: small: {old!r} is not in the block"
            text = text.replace(old, new)
        return text


def blocks(page: Path) -> list[Block]:
    """The fenced blocks of ``page`` with the marker on the line before each."""
    lines = page.read_text(encoding="utf-8").splitlines()
    found, i = [], 0
    while i < len(lines):
        match = FENCE.match(lines[i])
        if not match:
            i += 1
            continue
        start, language = i, match.group(1)
        i += 1
        body = []
        while i < len(lines) and not lines[i].startswith("```"):
            body.append(lines[i])
            i += 1
        marker = MARKER.match(lines[start - 1]) if start else None
        found.append(Block(page, start + 1, language, "\n".join(body),
                           marker.group(1) if marker else "", marker.group(2) if marker else ""))
        i += 1
    return found


def shell_blocks() -> list[Block]:
    return [b for page in PAGES for b in blocks(page) if b.language in SHELL_LANGUAGES]


def commands(block: Block) -> list[tuple[str, list[str]]]:
    """A console block's commands (continued lines joined) with the output lines shown after each."""
    result: list[tuple[str, list[str]]] = []
    lines = block.runnable_text().splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        i += 1
        if not line.startswith("$ "):
            assert result, f"{block.where}: output before the first command: {line!r}"
            if line.strip():
                result[-1][1].append(line.strip())
            continue
        command = line[2:]
        while command.endswith("\\") and i < len(lines):
            command = command[:-1] + " " + lines[i].strip()
            i += 1
        result.append((command, []))
    return result


def matches_in_order(expected: list[str], printed: str) -> str | None:
    """None if every expected line appears in ``printed`` in order (``…`` = any text), else the first missing."""
    lines = [line.strip() for line in printed.splitlines()]
    at = 0
    for want in expected:
        pattern = re.compile(".*".join(re.escape(part) for part in want.split("…")))
        while at < len(lines) and not pattern.fullmatch(lines[at]):
            at += 1
        if at == len(lines):
            return want
        at += 1
    return None


def workdir_for(tmp_path_factory, page: Path, cache: dict) -> Path:
    """One temporary folder per page, with the source tree's ``cq2l_ros`` and ``config`` linked in."""
    if page not in cache:
        folder = tmp_path_factory.mktemp(page.stem)
        for name in ("cq2l_ros", "config"):
            (folder / name).symlink_to(ROOT / name)
        cache[page] = folder
    return cache[page]


def environment() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("CQ2L_THREADS", "1")
    return env


def run(command: str, cwd: Path, where: str) -> str:
    result = subprocess.run(["bash", "-euo", "pipefail", "-c", command], cwd=cwd, env=environment(),
                            capture_output=True, text=True, timeout=COMMAND_TIMEOUT)
    printed = result.stdout + result.stderr
    assert result.returncode == 0, f"{where}: `{command}` exited {result.returncode}:\n{printed[-3000:]}"
    return printed


def test_every_shell_block_says_whether_it_runs():
    unmarked = [b.where for b in shell_blocks() if not b.marker]
    assert not unmarked, f"blocks without a <!-- runnable --> or <!-- not runnable: why --> marker: {unmarked}"
    unexplained = [b.where for b in shell_blocks() if b.marker == "not runnable" and not b.options.strip(" :")]
    assert not unexplained, f"not-runnable blocks must say why: {unexplained}"


def test_the_block_reader_finds_commands_outputs_and_wildcards():
    block = Block(ROOT / "README.md", 1, "console", '$ echo LONG \\\n  b\nSHORT b\n$ printf "x 1.5\\ny"\nx …\ny',
                  "runnable", ' small: "LONG" -> "SHORT"')
    assert commands(block) == [("echo SHORT  b", ["SHORT b"]), ('printf "x 1.5\\ny"', ["x …", "y"])]
    assert matches_in_order(["x …", "y"], "x 1.5\ny") is None
    assert matches_in_order(["y", "x …"], "x 1.5\ny") == "x …"


_workdirs: dict[Path, Path] = {}


@pytest.mark.parametrize("block", [b for b in shell_blocks() if b.marker == "runnable"], ids=lambda b: b.where)
def test_runnable_block(block: Block, tmp_path_factory):
    cwd = workdir_for(tmp_path_factory, block.page, _workdirs)
    if block.language != "console":
        run(block.runnable_text(), cwd, block.where)
        return
    for command, expected in commands(block):
        printed = run(command, cwd, block.where)
        missing = matches_in_order(expected, printed)
        assert missing is None, f"{block.where}: `{command}` no longer prints {missing!r}; it printed:\n{printed[-3000:]}"


def test_readme_is_read_in_five_minutes():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines"


WORDS_THAT_POINT_NOWHERE = re.compile(r"\b([Dd]esign card|DESIGN\.md|[Ii]ssues?\b|this machine|[Ss]essions?|[Hh]ere)\b")


def test_no_page_speaks_of_what_a_reader_cannot_follow():
    """No page points at what a reader cannot see (the tables generated from the code are the code's words)."""
    from cq2l_ros.nodes import docs

    hits = []
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        if page.name == "nodes.md":
            continue
        if docs.BEGIN in text:
            text = text.split(docs.BEGIN)[0] + text.split(docs.END)[1]
        for n, line in enumerate(text.splitlines(), 1):
            if WORDS_THAT_POINT_NOWHERE.search(line):
                hits.append(f"{page.relative_to(ROOT)}:{n}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)


def test_relative_links_point_at_files_and_headings_that_exist():
    link = re.compile(r"\]\(([^)#\s]*)(#[^)\s]*)?\)")
    broken = []
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for target, anchor in link.findall(text):
            if target.startswith(("http://", "https://", "mailto:")):
                continue
            path = (page.parent / target) if target else page
            if not path.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
            elif anchor and path.suffix == ".md" and anchor[1:] not in anchors(path):
                broken.append(f"{page.relative_to(ROOT)}: {target}{anchor}")
    assert not broken, broken


def anchors(page: Path) -> set[str]:
    """GitHub's anchors of a page's headings."""
    found = set()
    for line in page.read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            found.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return found


# ---- tables made from the code and from committed results ----------------------------------------


def test_node_tables_equal_the_nodes_parameter_tables():
    """README.md's and docs/nodes.md's node tables are what the nodes declare (regenerate with the command)."""
    from cq2l_ros.nodes import docs

    assert docs.main(["--root", str(ROOT), "--check"]) == 0, \
        "node tables are out of date: run python -m cq2l_ros.nodes.docs"


def test_node_tables_list_every_parameter_with_its_default_and_liveness():
    from cq2l_ros.nodes import docs

    text = docs.nodes_page()
    for name, (cls, _) in docs.NODES.items():
        section = text.split(f"#### {name}: ")[1].split("#### ")[0]
        rows = [line for line in section.splitlines() if line.startswith("| `")]
        params = [row for row in rows if "| live |" in row or row.count("|") == 7]
        for param in cls.PARAMETERS:
            row = next(r for r in params if r.startswith(f"| `{param.name}` |"))
            assert docs.default_text(param) in row
            assert (" live |" in row) == param.live, row


def test_readme_lists_every_parameter_with_its_type_default_and_liveness():
    """The README's compact lists name each node's parameters (or the shared list does), exactly once."""
    from cq2l_ros.nodes import docs
    from cq2l_ros.nodes.common import _type_name

    text = docs.compact_node_tables()
    shared_part = text.split("#### ")[0]
    for name, (cls, _) in docs.NODES.items():
        section = text.split(f"#### {name}: ")[1].split("#### ")[0]
        for param in cls.PARAMETERS:
            live = ", live" if param.live else ""
            entry = f"`{param.name}` ({_type_name(param.type)}, {docs.default_text(param)}{live})"
            where = shared_part if param.name in docs.SHARED_PARAMETERS else section
            assert where.count(entry) == 1, (name, entry)
            if param.name in docs.SHARED_PARAMETERS:
                assert name in shared_part.split(entry)[1].split("·")[0], (name, param.name)
                assert f"`{param.name}` (" not in section, (name, param.name)


#: The services rclpy gives every node (parameters, type description, logger levels).
RCLPY_SERVICES = {"describe_parameters", "get_parameter_types", "get_parameters", "list_parameters",
                  "set_parameters", "set_parameters_atomically", "get_type_description",
                  "get_logger_levels", "set_logger_levels"}


def test_node_topics_are_the_ones_a_started_node_has(graph):
    """The tables' topics are the publishers and subscriptions of started nodes, and no node has services of its own."""
    from cq2l_ros.nodes import docs

    for name, kwargs in (("policy_node", {}), ("gym_bridge_node", {}), ("trainer_node", {})):
        cls, topics = docs.NODES[name]
        node = graph.add(cls(context=graph.context, **kwargs))
        subscribed = {n.lstrip("/") for n, _ in node.get_subscriber_names_and_types_by_node(name, "/")}
        published = {n.lstrip("/") for n, _ in node.get_publisher_names_and_types_by_node(name, "/")}
        always_or_default = [t for t in topics if t.when in ("", "no `mapping_file`", "`interface: lockstep`",
                                                            "`subscribe: true`", "`subscribe_model: true`")]
        for topic in always_or_default:
            seen = subscribed if topic.direction == "sub" else published
            assert topic.name.lstrip("/") in seen, (name, topic.name, sorted(seen))
        services = {n.rsplit("/", 1)[-1] for n, _ in node.get_service_names_and_types_by_node(name, "/")}
        assert services <= RCLPY_SERVICES, (name, sorted(services - RCLPY_SERVICES))  # "none of their own"
        rclpy_own = {"parameter_events", "rosout"}
        documented = {t.name.lstrip("/") for t in topics}
        assert (subscribed | published) - rclpy_own <= documented, (name, sorted((subscribed | published) - documented))


RESULTS_TABLE = "<!-- results table: docs/results/summary.csv, learner cq2l, rule fqe_final -->"


def test_readme_results_table_is_read_from_the_committed_results():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert RESULTS_TABLE in text
    table = text.split(RESULTS_TABLE)[1].strip().split("\n\n")[0].splitlines()[2:]
    with open(ROOT / "docs" / "results" / "summary.csv", encoding="utf-8") as f:
        rows = {r["dataset"]: r for r in csv.DictReader(f) if r["learner"] == "cq2l" and r["rule"] == "fqe_final"}
    shown = {}
    for line in table:
        cells = [c.strip().strip("*`") for c in line.strip("|").split("|")]
        shown[cells[0]] = cells
    assert set(shown) == set(rows), sorted(set(shown) ^ set(rows))
    for dataset, row in rows.items():
        cells = shown[dataset]
        iqm = f"{float(row['iqm']):.1f} [{float(row['ci_low']):.1f}, {float(row['ci_high']):.1f}]"
        assert cells[1] == iqm, (dataset, cells[1], iqm)
        assert float(cells[2]) == pytest.approx(float(row["goal_seed_fraction"])), dataset
        if not dataset.endswith("/random"):
            assert cells[3] == ("yes" if row["goal_met"] == "True" else "no"), dataset
    goal_sets = [r for d, r in rows.items() if not d.endswith("/random")]
    met = sum(r["goal_met"] == "True" for r in goal_sets)
    assert f"meets the goal on {met} of the {len(goal_sets)} non-random datasets" in text


def test_reproduce_list_names_a_learner_it_cannot_run_and_why(monkeypatch, capsys):
    """`cq2l reproduce --list` without d3rlpy said '0 runs' and not why."""
    from cq2l_ros import study
    from cq2l_ros.peers import d3rlpy_cql

    monkeypatch.setattr(d3rlpy_cql, "unavailable", lambda: "d3rlpy is not installed: pip install ...")
    assert study.main(["--list", "--part", "cartpole/dqn-s3"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    d3rlpy = [line for line in lines if line.startswith("cartpole/dqn-s3/d3rlpy:")]
    assert d3rlpy == ["cartpole/dqn-s3/d3rlpy: 0 runs of 30000 updates; d3rlpy_cql skipped: "
                      "d3rlpy is not installed: pip install ..."]


def _summary(path: str) -> dict[tuple[str, str, str], dict[str, str]]:
    with open(ROOT / path, encoding="utf-8") as f:
        return {(r["dataset"], r["learner"], r["rule"]): r for r in csv.DictReader(f)}


def _table_after(page: str, header_start: str) -> list[list[str]]:
    """The body rows (cells, bold and code marks removed) of the table whose header starts so."""
    lines = (ROOT / page).read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip().replace("**", "").strip("`") for c in line.strip().strip("|").split("|")])
    return rows


def _number(text: str) -> float:
    return float(text.replace("−", "-"))


def _iqm_ci(row: dict[str, str]) -> str:
    return f"{float(row['iqm']):.1f} [{float(row['ci_low']):.1f}, {float(row['ci_high']):.1f}]"


def test_learning_study_headline_table_is_the_committed_summary():
    rows = _summary("docs/results/summary.csv")
    table = _table_after("docs/learning.md", "| dataset | choice data | fqe_final IQM")
    assert len(table) == 15
    for cells in table:
        dataset = cells[0]
        final, default = rows[(dataset, "cq2l", "fqe_final")], rows[(dataset, "cq2l", "default")]
        assert cells[2] == _iqm_ci(final), dataset
        assert _number(cells[3]) == pytest.approx(float(final["goal_seed_fraction"])), dataset
        if not dataset.endswith("/random"):
            assert cells[4] == ("yes" if final["goal_met"] == "True" else "no"), dataset
        assert cells[5] == _iqm_ci(default), dataset
        assert _number(cells[6]) == pytest.approx(float(default["goal_seed_fraction"])), dataset
        for cell, rule in ((cells[7], "fqe"), (cells[8], "oracle")):
            assert _number(cell) == pytest.approx(float(rows[(dataset, "cq2l", rule)]["iqm"]), abs=0.051), (dataset, rule)
        assert _number(cells[9]) == pytest.approx(float(final["hindsight_iqm"]), abs=0.051), dataset


ABLATION_COLUMNS = {"CQ2L": "cq2l", "CQ2L/D": "cq2l_d", "CQ2L/C": "cq2l_c", "VQ-DQN": "vqdqn",
                    "CQL, MLP 4-5-5-2": "cql_mlp", "single-qubit CQ2L": "cq2l_single", "BC": "bc",
                    "d3rlpy DiscreteCQL": "d3rlpy_cql"}


@pytest.mark.parametrize("summary, header", [
    ("docs/results/batch-16/summary.csv", "| dataset | CQ2L | CQ2L/D | CQ2L/C | VQ-DQN | CQL, MLP 4-5-5-2 | BC |"),
    ("docs/results/summary.csv", "| dataset | CQ2L | CQ2L/D | CQ2L/C | VQ-DQN | CQL, MLP 4-5-5-2 | single-qubit"),
])
def test_learning_study_ablation_tables_are_the_committed_summaries(summary, header):
    rows = _summary(summary)
    lines = (ROOT / "docs/learning.md").read_text(encoding="utf-8").splitlines()
    names = [c.strip() for c in next(line for line in lines if line.startswith(header)).strip("|").split("|")][1:]
    checked = 0
    for cells in _table_after("docs/learning.md", header):
        dataset = cells[0]
        for name, cell in zip(names, cells[1:]):
            row = rows.get((dataset, ABLATION_COLUMNS[name], "fqe_final"))
            assert (row is None) == (cell == ""), (dataset, name, cell)
            if row is not None:
                iqm, share = cell.rstrip(")").split(" (")
                assert _number(iqm) == pytest.approx(float(row["iqm"]), abs=0.051), (dataset, name)
                assert _number(share) == pytest.approx(float(row["goal_seed_fraction"])), (dataset, name)
                checked += 1
    assert checked >= 12

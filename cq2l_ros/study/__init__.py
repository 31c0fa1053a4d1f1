"""``cq2l reproduce``: the learning study, from datasets to ``docs/results/``.

The study is data (``default_plan``): per environment, its datasets (``datasets.dataset_specs``),
and per learner a tuning grid of the same size for every learner (three configurations: α for
the conservative learners, the encoding / input scaling for the ones without a penalty, the
batch size for behaviour cloning), each configuration trained on ``SEEDS`` training seeds.
CQ2L trains on every dataset, the other learners on the ``ABLATION`` datasets
(``--every-learner``: every learner everywhere).

Phases, in this order, for each part (one environment and dataset):

1. **tune**: every run is ``cq2l train --select fqe`` (the real training path): its candidate
   checkpoints, each scored offline on the protocol's held-out episodes of the data by FQE
   (``selection``) and by the held-out TD error, and on validation episodes (the curve), which
   only the oracle rule reads. A finished run (``run.json``) is skipped: re-running resumes.
2. **choose**: per training seed, each rule picks a (configuration, checkpoint) among all of
   that learner's candidates: ``fqe`` (the headline), ``td`` (cheaper), ``oracle`` (validation
   episodes; reported beside the offline rules, as the oracle it is) and ``default`` (the grid's
   first configuration, final checkpoint: no selection). The choices are written before any
   test episode is played.
3. **test**: every candidate is played on the protocol's test episodes of its training seed
   (``TEST_EPISODES``), the only place the study reads them.

The package holds one module per phase (``plan``, ``tune``, ``choose``, ``test``, ``report``,
``figures``) and the command (``command``); every name is also importable from
``cq2l_ros.study``.

Commands (``python -m cq2l_ros.study ARGS`` is the same as ``cq2l reproduce ARGS``)::

    cq2l reproduce --list                                  # the parts and their run counts
    cq2l reproduce --estimate --jobs 2                     # measured cost per learner, time per part
    cq2l reproduce --part cartpole/dqn-s1/quantum --jobs 2 # one part (resumable), then docs/results/
    cq2l reproduce --part cartpole --jobs 2                # every part of an environment, in turn
    cq2l reproduce --report-only                           # rewrite docs/results/ from finished parts
    cq2l reproduce --quick                                 # the smoke run (under runs/reproduce_quick)

``write_results`` then turns every finished part into ``runs.csv``, ``selections.csv``,
``summary.csv`` (IQM and 95% stratified-bootstrap CIs by ``protocol.interval_estimates``,
fraction of seeds solved, per rule), ``criterion.csv`` and ``correlation.csv`` (Spearman of each
criterion against the test return), figures (matplotlib, optional) and a README.
"""

from __future__ import annotations

from cq2l_ros.study.choose import (  # noqa: F401  (the study's names, as before the split)
    _finite,
    choose,
)
from cq2l_ros.study.command import (  # noqa: F401  (the study's names, as before the split)
    _bad,
    add_parser,
    cmd_reproduce,
    estimate,
    main,
    only_learners,
    parts_lost,
    run_part,
    select_parts,
)
from cq2l_ros.study.figures import (  # noqa: F401  (the study's names, as before the split)
    _DATASET_MARKERS,
    _IQM_RULES,
    FIGURE_DPI,
    FIGURE_WIDTH,
    _dataset_styles,
    _environments,
    _goal_label,
    _learner_colours,
    _learner_rank,
    _save,
    _short,
    _slug,
    _value,
    ablation_figure,
    criterion_figure,
    iqm_figure,
    plot_results,
)
from cq2l_ros.study.plan import (  # noqa: F401  (the study's names, as before the split)
    _ALPHA_GRID,
    _BUT_D3RLPY,
    _INPUT_GRID,
    _OTHER_VALUE,
    _QUANTUM,
    ABLATION,
    ALPHAS,
    BOOTSTRAP_REPS,
    CANDIDATES,
    EVAL_EPISODES,
    EVAL_POINTS,
    HEADLINE_LEARNER,
    HEADLINE_RULE,
    LEARNERS,
    PAPER,
    QUICK,
    RULES,
    SEEDS,
    TEST_EPISODES,
    Config,
    DatasetPlan,
    EnvPlan,
    LearnerPlan,
    Part,
    RunSpec,
    StudyPlan,
    _dataset_plans,
    _env_steps_and_flags,
    config_label,
    default_plan,
    part_name,
    part_runs,
    quick_plan,
    unavailable_learners,
)
from cq2l_ros.study.report import (  # noqa: F401  (the study's names, as before the split)
    CORRELATION_COLUMNS,
    CRITERION_COLUMNS,
    RUN_COLUMNS,
    SELECTION_COLUMNS,
    SUMMARY_COLUMNS,
    _fmt,
    _num,
    _yes_no,
    collect_rows,
    finished_parts,
    load_part,
    results_readme,
    summarise,
    write_csv,
    write_results,
)
from cq2l_ros.study.test import (  # noqa: F401  (the study's names, as before the split)
    _file_digest,
    _test_task,
    test_returns,
)
from cq2l_ros.study.tune import (  # noqa: F401  (the study's names, as before the split)
    _cq2l_candidates,
    _read_curve,
    _split_data,
    _stack_groups,
    _train_cq2l,
    _train_d3rlpy,
    _tune_task,
    candidate_q_values,
    evaluate_batched,
    learner_base_flags,
    refresh_fqe,
    score_run,
    train_flags,
    train_request,
    tune,
    tune_group,
    tune_run,
)

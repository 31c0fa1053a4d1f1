"""Where the package's shipped files are: the bundled bag and the config YAML files."""

from __future__ import annotations

import sys
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
#: The CartPole-v0 dataset shipped inside the package (made by ``cq2l collect``, see README).
BUNDLED_BAG = PACKAGE_DIR / "data" / "bags" / "cartpole_dqn"


def config_dir() -> Path:
    """``config/``: the ament share folder on a ROS install, else the venv's, else the source tree's."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory("cq2l_ros")) / "config")
    except Exception:  # noqa: BLE001 - no ament index, or the package is not in it
        pass
    candidates += [Path(sys.prefix) / "share" / "cq2l_ros" / "config", PACKAGE_DIR.parent / "config"]
    for path in candidates:
        if (path / "cartpole.yaml").exists():
            return path
    raise FileNotFoundError("cannot find the cq2l_ros config folder (looked in: " + ", ".join(map(str, candidates)) + ")")


def config_file(env_id: str) -> Path:
    """The YAML parameter file of ``env_id``."""
    name = {"CartPole-v0": "cartpole", "Acrobot-v1": "acrobot", "MountainCar-v0": "mountaincar"}[env_id]
    return config_dir() / f"{name}.yaml"

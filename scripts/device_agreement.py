"""The package's noise model against a device's: ``python scripts/device_agreement.py
[--checkpoint FILE] [--backend fake_sherbrooke] [--observations 100] [--out FILE]`` (see
``cq2l_ros/export/agreement.py``).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cq2l_ros.threads import limit_threads  # noqa: E402

limit_threads()

from cq2l_ros.export.agreement import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())

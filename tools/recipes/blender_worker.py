"""Recipe: a Dask worker whose Python is Blender's, for `batch --scheduler tcp://HOST:PORT`
(docs/batch.md, "Blender as the workers' Python").

    PYTHONPATH=DASK_SITE:EXTENSION_SITE blender --background --factory-startup --python-use-system-env \\
        --python tools/recipes/blender_worker.py -- tcp://HOST:PORT [--name NAME]

DASK_SITE: dask and distributed for Blender's Python (`pip install --target DIR --python-version
3.13 --only-binary=:all: dask[distributed]`, the pins of requirements.txt); EXTENSION_SITE: the
installed extension's wheels (USER/extensions/.local/lib/python3.13/site-packages). The worker
runs in this Blender process (no nanny: a nanny would start its worker with Blender's
executable as if it were a Python), one task at a time; each step's command runs in a child
`blender --background` (batch/steps.py, `command`).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # Blender runs this file as a script
from recipe_log import script_args  # noqa: E402

argv = script_args()
if not argv:
    print("blender_worker: usage: ... -- tcp://HOST:PORT [--name NAME]", file=sys.stderr)
    sys.exit(2)
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the checkout: facelight_addon for the tasks
from distributed.cli.dask_worker import main  # noqa: E402

name = argv[argv.index("--name") + 1] if "--name" in argv else "blender-worker"
sys.argv = ["dask-worker", argv[0], "--no-nanny", "--nthreads", "1", "--name", name, "--no-dashboard"]
main()

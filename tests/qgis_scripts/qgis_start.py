"""Start QGIS headless for the scripts in this folder (run by the SYSTEM Python that has QGIS's bindings).

These scripts are not tests: ``tests/test_qgis.py`` runs them with ``/usr/bin/python3`` in a
subprocess, reads the JSON report each one writes and asserts on it. QGIS 3.22 may crash while the
interpreter exits, so :func:`finish` ends the process with ``os._exit`` after the report is written.
"""
import json
import os
import sys
import traceback

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
os.environ.setdefault("GDAL_PAM_ENABLED", "NO")  # QGIS's statistics must not leave .aux.xml beside inputs

from qgis.core import QgsApplication  # noqa: E402

_app = None


def start(profile_dir=None, processing=False):
    """Initialise QGIS (``profile_dir``: a fresh profile folder) and, optionally, Processing."""
    global _app
    _app = QgsApplication([], False, profile_dir or "")
    _app.setPrefixPath("/usr", True)
    _app.initQgis()
    if processing:
        plugins = os.path.join(QgsApplication.pkgDataPath(), "python", "plugins")
        if plugins not in sys.path:
            sys.path.insert(0, plugins)
        from processing.core.Processing import Processing
        Processing.initialize()
    return _app


def run(main):
    """Run ``main(args) -> report dict`` with ``sys.argv[1]`` (JSON args file) and write ``sys.argv[2]``."""
    with open(sys.argv[1], encoding="utf-8") as f:
        args = json.load(f)
    code = 0
    try:
        report = main(args)
    except Exception:  # noqa: BLE001 - the report carries the traceback to the test
        report = {"script_error": traceback.format_exc()}
        code = 1
    with open(sys.argv[2], "w", encoding="utf-8") as f:
        json.dump(report, f, indent=1, default=str)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)

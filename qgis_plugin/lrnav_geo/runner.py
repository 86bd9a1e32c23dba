"""Run the ``lrnav-geo`` command for an algorithm: JSON progress events -> the Processing feedback.

The command is started as ``lrnav-geo --progress json COMMAND ARGS...``; it writes one JSON object per
line on stderr (``{"event": "progress", "step", "done", "total", "unit"}``,
``{"event": "error", "message", "exit_code"}``) and its normal report on stdout. Progress becomes
``feedback.setProgress``; other lines go to the Processing log; cancelling in the Toolbox sends the
process SIGTERM (the command removes its temporary files and leaves no half-written output); a
failure raises :class:`QgsProcessingException` with the command's one-line message.

No QGIS import at module level beyond ``qgis.core``, so the module is importable by ``qgis_process``.
"""
import json
import os
import queue
import shutil
import subprocess
import threading

from qgis.core import QgsProcessingException

#: environment variable naming the lrnav-geo executable (overrides the PATH, not the provider setting)
EXECUTABLE_ENV = "LRNAV_GEO"
#: provider setting holding the executable path (Settings > Options > Processing > Providers)
EXECUTABLE_SETTING = "LRNAVGEO_EXECUTABLE"


def find_executable():
    """The lrnav-geo executable: the provider setting, else ``$LRNAV_GEO``, else ``lrnav-geo`` on the PATH."""
    configured = ""
    try:
        from processing.core.ProcessingConfig import ProcessingConfig
        configured = ProcessingConfig.getSetting(EXECUTABLE_SETTING) or ""
    except Exception:  # noqa: BLE001 - Processing's Python side absent: fall back to the environment
        configured = ""
    for candidate in (configured, os.environ.get(EXECUTABLE_ENV, "")):
        candidate = str(candidate).strip()
        if candidate:
            if os.path.isfile(candidate) and os.access(candidate, os.X_OK):
                return candidate
            found = shutil.which(candidate)
            if found:
                return found
            raise QgsProcessingException(
                f"the lrnav-geo executable {candidate!r} (from the provider setting or ${EXECUTABLE_ENV}) "
                f"does not exist or is not executable; fix the path in Settings > Options > Processing > "
                f"Providers > lrnav-geo")
    found = shutil.which("lrnav-geo")
    if found:
        return found
    raise QgsProcessingException(
        "the lrnav-geo command was not found on the PATH; install it (pip install lrnav-geo) and set its path in "
        f"Settings > Options > Processing > Providers > lrnav-geo, or in the {EXECUTABLE_ENV} environment variable")


def run_lrnav(command, args, feedback, *, executable=None):
    """Run ``lrnav-geo --progress json COMMAND ARGS`` and return its stdout lines.

    Raises
    ------
    QgsProcessingException
        The command failed (its one-line message), could not be started, or was cancelled.
    """
    exe = executable or find_executable()
    argv = [exe, "--progress", "json", command] + [str(a) for a in args]
    if feedback is not None:
        feedback.pushCommandInfo(" ".join(_quote(a) for a in argv))
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)  # QGIS's own Python path must not leak into the tool's interpreter
    env.pop("PYTHONHOME", None)
    env["PYTHONUNBUFFERED"] = "1"
    try:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                env=env, text=True, encoding="utf-8", errors="replace", bufsize=1)
    except OSError as exc:
        raise QgsProcessingException(f"could not start {exe}: {exc}") from None

    lines = queue.Queue()

    def pump(stream, name):
        for line in stream:
            lines.put((name, line.rstrip("\n")))
        lines.put((name, None))

    threads = [threading.Thread(target=pump, args=(proc.stdout, "out"), daemon=True),
               threading.Thread(target=pump, args=(proc.stderr, "err"), daemon=True)]
    for t in threads:
        t.start()
    open_streams, stdout_lines, errors, other_err = 2, [], [], []
    cancelled = False
    while open_streams:
        if feedback is not None and feedback.isCanceled() and not cancelled:
            cancelled = True
            proc.terminate()
        try:
            name, line = lines.get(timeout=0.1)
        except queue.Empty:
            continue
        if line is None:
            open_streams -= 1
            continue
        if name == "out":
            stdout_lines.append(line)
            if feedback is not None and line.strip():
                feedback.pushConsoleInfo(line)
            continue
        event = _parse_event(line)
        if event is None:
            other_err.append(line)
            if feedback is not None and line.strip():
                (feedback.pushWarning if line.startswith("warning") else feedback.pushConsoleInfo)(line)
        elif event.get("event") == "progress":
            _report_progress(feedback, event)
        elif event.get("event") == "error":
            errors.append(str(event.get("message", "")))
    code = proc.wait()
    if cancelled:
        raise QgsProcessingException("cancelled; lrnav-geo left no half-written output")
    if code != 0:
        if errors:
            message = errors[-1]
        else:
            tail = [ln for ln in other_err if ln.strip()]
            message = tail[-1] if tail else f"lrnav-geo {command} failed with exit code {code}"
            if message.startswith("error: "):
                message = message[len("error: "):]
        raise QgsProcessingException(message)
    return stdout_lines


def _parse_event(line):
    if not line.startswith("{"):
        return None
    try:
        event = json.loads(line)
    except ValueError:
        return None
    return event if isinstance(event, dict) and "event" in event else None


def _report_progress(feedback, event):
    if feedback is None:
        return
    done, total = event.get("done"), event.get("total")
    if isinstance(done, (int, float)) and isinstance(total, (int, float)) and total > 0:
        feedback.setProgress(max(0.0, min(100.0, 100.0 * done / total)))
    step = event.get("step")
    if step:
        feedback.setProgressText(str(step))


def _quote(arg):
    return arg if arg and all(c.isalnum() or c in "-_./=:,+@" for c in arg) else repr(arg)

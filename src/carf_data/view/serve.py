"""Opening a view: the `rerun` executable, a native viewer, the web viewer on 127.0.0.1."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

from carf_data.core import outputs
from carf_data.core.errors import CarfError
from carf_data.view.config import DEFAULTS, ViewConfig


def rerun_binary() -> str | None:
    """The `rerun` executable shipped with rerun-sdk (or on PATH)."""
    try:
        import rerun_cli

        p = Path(rerun_cli.__file__).parent / "rerun"
        if p.is_file():
            return str(p)
    except ImportError:
        pass
    return shutil.which("rerun")


def can_spawn_viewer() -> bool:
    """A native viewer can be opened: a display is set and the `rerun` executable exists."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and rerun_binary() is not None


def _port_open(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def serve_web(files: list[Path], cfg: ViewConfig = DEFAULTS) -> tuple[int, str]:
    """Start `rerun FILES --serve-web` on 127.0.0.1 in the background; return (pid, viewer URL)."""
    binary = rerun_binary()
    if binary is None:
        raise CarfError("the `rerun` executable is missing", hint="reinstall rerun-sdk")
    folder = files[0].parent
    for port in (cfg.web_port, cfg.grpc_port):
        if _port_open(port):
            raise CarfError(f"port {port} on 127.0.0.1 is in use (another viewer?)",
                            hint=f"stop it, or open the recordings with `rerun {folder}`")
    log = folder / "serve.log"
    cmd = [binary, *map(str, files), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(cfg.web_port),
           "--port", str(cfg.grpc_port)]
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)  # keeps serving after carf exits
    outputs.add_files([log])  # the view folder's own file: replaced with the view
    deadline = time.monotonic() + cfg.serve_wait_s
    while not _port_open(cfg.web_port):
        if proc.poll() is not None or time.monotonic() > deadline:
            if proc.poll() is None:
                proc.kill()
            tail = log.read_text(errors="replace").strip().splitlines()[-1:] or ["no output"]
            raise CarfError(f"the web viewer did not start ({tail[0]})", path=str(log))
        time.sleep(0.1)
    from urllib.parse import quote

    url = f"http://127.0.0.1:{cfg.web_port}/?url={quote(f'rerun+http://127.0.0.1:{cfg.grpc_port}/proxy', safe='')}"
    return proc.pid, url


def spawn_viewer(path: Path) -> int:
    """Open ``path`` in a native viewer, detached from carf; returns its pid."""
    proc = subprocess.Popen([rerun_binary(), str(path)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    return proc.pid

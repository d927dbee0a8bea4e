"""franky-sim, the FR3 simulator that speaks libfranka's protocol, as a process of its own.

``franky-sim -s mujoco`` (the ``franky-sim`` package, the ``dev`` extra) serves libfranka's
TCP (port 1337) and UDP protocol for one FR3 in MuJoCo, on the first free loopback address
(127.0.0.1, else 127.0.0.2, ...: servers side by side each get their own). It adds gravity
compensation to the commanded torque and clips it (87 / 12 N m), as the real robot does.
The tests and ``geoservo bench`` start one with :func:`franky_sim`. (The default simulator,
``-s auto``, tries Genesis first: ``mujoco`` is named.)
"""

from __future__ import annotations

import os
import queue
import re
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

#: franky-sim prints this line once it serves.
READY = re.compile(r"Connect to the server using '([^']+)'")
_LAUNCH = (
    "import sys; from franky_sim.run_server import main; sys.argv = ['franky-sim', '-s', 'mujoco']; main()"
)


def unavailable() -> str | None:
    """Why franky-sim cannot run here (``None``: it can): a module that does not import."""
    for module, why in (("pylibfranka", "libfranka's Python bindings"), ("franky_sim", "the simulator")):
        try:
            __import__(module)
        except Exception as exc:  # an ImportError, or a binding that fails to load
            return f"{module} ({why}) cannot be imported: {exc}; pip install 'geoservo[franka,dev]'"
    return None


@contextmanager
def franky_sim(timeout_s: float = 120.0) -> Iterator[str]:
    """Run ``franky-sim -s mujoco`` for the ``with`` block; yields the address it serves.

    Raises:
        RuntimeError: it exited or did not start within ``timeout_s`` (its output in the message).
    """
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-c", _LAUNCH],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
        env=env,
    )
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, name="franky-sim-output", daemon=True).start()
    seen: list[str] = []
    try:
        while True:
            try:
                line = lines.get(timeout=timeout_s)
            except queue.Empty:
                raise RuntimeError(
                    f"franky-sim did not start within {timeout_s:.0f} s: {''.join(seen)}"
                ) from None
            if line is None:
                raise RuntimeError(f"franky-sim exited with {proc.wait()}: {''.join(seen)}")
            seen.append(line)
            m = READY.search(line)
            if m:
                break
        yield m.group(1)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


__all__ = ["READY", "franky_sim", "unavailable"]

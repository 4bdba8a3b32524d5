"""Two network namespaces joined by a veth pair: the onboard computer and the topside
PC on one machine, the veth their tether. A test tool (the tether test, bench/tether.py);
it needs root and ``ip`` (iproute2), and touches nothing outside the namespaces it makes.

    with Tether() as tether:                     # onboard 10.77.0.1/30 <-veth-> topside 10.77.0.2/30
        tether.popen("onboard", [sys.executable, "-m", "shared.router", ...])
        tether.call("topside", httpx.get, "http://127.0.0.1:8000/api/v1/status")
        tether.cut(); tether.restore()           # the tether's link down, and up again

Each namespace has its own loopback, so the same ports (7447, 5760, 8000) serve in both.
Processes run there through ``ip netns exec``; a function of this process runs there in
a thread of its own (a thread's sockets live in the namespace it entered: ``setns``).
Everything is removed on exit, when a test fails too.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import threading
import uuid
from pathlib import Path
from typing import Any, Callable

CLONE_NEWNET = 0x40000000
ONBOARD_ADDRESS, TOPSIDE_ADDRESS = "10.77.0.1", "10.77.0.2"


def unavailable() -> str | None:
    """Why namespaces cannot be made here (a skip reason), or None."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"tprobe{uuid.uuid4().hex[:6]}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    result = subprocess.run(["ip", *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")


class Tether:
    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.names = {"onboard": f"tpon{tag}", "topside": f"tptop{tag}"}
        self.interfaces = {"onboard": f"tvon{tag}", "topside": f"tvtop{tag}"}   # <= 15 characters
        self.addresses = {"onboard": ONBOARD_ADDRESS, "topside": TOPSIDE_ADDRESS}
        self._processes: list[subprocess.Popen] = []

    # ------------------------------------------------------------------ set up, tear down
    def __enter__(self) -> "Tether":
        try:
            for side, ns in self.names.items():
                _ip("netns", "add", ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            _ip("link", "add", self.interfaces["onboard"], "netns", self.names["onboard"], "type", "veth",
                "peer", "name", self.interfaces["topside"], "netns", self.names["topside"])
            for side, ns in self.names.items():
                _ip("-n", ns, "addr", "add", f"{self.addresses[side]}/30", "dev", self.interfaces[side])
                _ip("-n", ns, "link", "set", self.interfaces[side], "up")
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        for process in reversed(self._processes):
            if process.poll() is None:
                process.terminate()
        for process in self._processes:
            try:
                process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        for ns in self.names.values():   # deleting a namespace deletes its end of the veth, and so the pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

    # ------------------------------------------------------------------ use
    def popen(self, side: str, argv: list[str], log: Path, env: dict[str, str] | None = None,
              **kwargs: Any) -> subprocess.Popen:
        """Start ``argv`` in the ``side`` namespace, its output to ``log``; stopped on exit."""
        process = subprocess.Popen(["ip", "netns", "exec", self.names[side], *argv], env=env,
                                   stdout=open(log, "ab"), stderr=subprocess.STDOUT, **kwargs)
        self._processes.append(process)
        return process

    def call(self, side: str, function: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """``function(*args)`` in a thread inside the ``side`` namespace; its result, or its exception."""
        outcome: dict[str, Any] = {}

        def run() -> None:
            try:
                self.enter(side)
                outcome["value"] = function(*args, **kwargs)
            except BaseException as exc:  # handed back to the caller
                outcome["error"] = exc

        thread = threading.Thread(target=run, name=f"in-{side}")
        thread.start()
        thread.join()
        if "error" in outcome:
            raise outcome["error"]
        return outcome.get("value")

    def thread(self, side: str, function: Callable[[], None]) -> threading.Thread:
        """A started daemon thread running ``function`` inside the ``side`` namespace."""
        def run() -> None:
            self.enter(side)
            function()

        thread = threading.Thread(target=run, name=f"in-{side}", daemon=True)
        thread.start()
        return thread

    def enter(self, side: str) -> None:
        """Move the calling thread into the ``side`` namespace (threads it starts follow it)."""
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        fd = os.open(f"/run/netns/{self.names[side]}", os.O_RDONLY)
        try:
            if libc.setns(fd, CLONE_NEWNET) != 0:
                raise OSError(ctypes.get_errno(), f"setns into {self.names[side]}")
        finally:
            os.close(fd)

    def cut(self) -> None:
        """The tether's link goes down (the topside's end): nothing crosses until :meth:`restore`."""
        _ip("-n", self.names["topside"], "link", "set", self.interfaces["topside"], "down")

    def restore(self) -> None:
        _ip("-n", self.names["topside"], "link", "set", self.interfaces["topside"], "up")

"""The VIO back end in a process of its own (``BackendConf.placement`` ``PROCESS``): the calls of
:class:`runtime.vio.backend.Backend`, served by a child process over a pipe, with a keyframe update that the
caller submits and collects later.

Why a process: GTSAM holds the GIL while it optimises (measured: an optimisation on a side thread stalled the
main thread for 11.7 s), so on a thread the smoother would still stop the frame path and the VPR worker. The
child is a fresh interpreter (``python -m runtime.vio.remote``) on two pipes: never a ``fork`` (the parent runs
the VPR worker's threads and torch's pools), and not multiprocessing's ``spawn``, which runs the caller's main
script again in the child (a script without a ``__main__`` guard would start the flight over in it).

The child runs the very same :class:`Backend` on the same inputs in the same order, so the smoothed states are
the inline ones. A child that dies (a crash in the solver) is started again and the call raises
:class:`BackendError`: the estimator resets, as for a failed optimisation.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import weakref
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, NoReturn

from runtime.camera import PinholeRadTan
from runtime.vio.backend import BackendError, KfState
from runtime.vio.conf import VioConf


@dataclass(frozen=True)
class Reply:
    """The child's answer to one call: its value or the exception it raised, the back end's public state after
    it, and the call's CPU and wall seconds in the child."""

    value: Any
    error: BaseException | None
    started: bool
    z_ground: float | None
    ground_chain: bool
    k: int
    window_residual_px: float | None
    cpu_s: float
    wall_s: float


def serve(conn: _Duplex) -> None:
    """The child's loop: the camera and configuration first, then ``(method, args, kwargs, reply)`` messages until
    ``None`` or the pipe closes (the parent is gone)."""
    from runtime.vio.backend import Backend
    from runtime.vio.imu import preintegration_params

    try:
        camera, conf = conn.recv()
    except (EOFError, OSError):
        return
    backend = Backend(camera, conf, preintegration_params(conf.imu))
    backend.started = False
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        method, args, kwargs, want_reply = msg
        c0, w0 = time.thread_time(), time.perf_counter()
        value, error = None, None
        try:
            value = getattr(backend, method)(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001  # handed to the caller, who raises it
            error = exc
        if want_reply:
            started = bool(getattr(backend, "started", False))
            reply = Reply(value, error, started, backend.z_ground if started else None,
                          bool(started and backend.ground_chain), int(getattr(backend, "k", 0)),
                          getattr(backend, "window_residual_px", None),
                          time.thread_time() - c0, time.perf_counter() - w0)
            try:
                conn.send(reply)
            except OSError:
                return  # the parent is gone
            except Exception as exc:  # noqa: BLE001  # an exception that does not pickle
                conn.send(Reply(None, BackendError(f"{type(exc).__name__}: {exc}"), False, None, False, 0, None,
                                0.0, 0.0))


class RemoteBackend:
    """:class:`Backend`'s calls in a child process. ``start`` and ``add_initial_tracks`` are synchronous (rare);
    ``submit_keyframe`` sends a keyframe and :meth:`collect` waits for its state (``add_keyframe`` is both).
    ``last_cpu_s``/``last_wall_s``: the child's time for the last collected keyframe."""

    def __init__(self, camera: PinholeRadTan, conf: VioConf) -> None:
        self._camera, self._conf = camera, conf
        self._started = False
        self.z_ground: float | None = None
        self.k = 0
        self.window_residual_px: float | None = None
        self.last_cpu_s = self.last_wall_s = 0.0
        self.restarts = 0
        self._ground = False
        self._in_flight = False
        self._spawn()

    def _spawn(self) -> None:
        down_r, down_w = os.pipe()  # parent -> child
        up_r, up_w = os.pipe()  # child -> parent
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
        self._proc = subprocess.Popen([sys.executable, "-m", "runtime.vio.remote", str(down_r), str(up_w)],
                                      pass_fds=(down_r, up_w), env=env, stdin=subprocess.DEVNULL)
        os.close(down_r)
        os.close(up_w)
        self._conn = _Duplex(Connection(up_r, writable=False), Connection(down_w, readable=False))
        # an estimator dropped without close(): its child sees the pipe close and ends
        self._finalizer = weakref.finalize(self, _shutdown, self._conn, self._proc)
        self._conn.send((self._camera, self._conf))

    # --- the back end's public state -----------------------------------------------------------------
    @property
    def started(self) -> bool:
        return self._started

    @started.setter
    def started(self, value: bool) -> None:
        if not value:
            self.discard()  # the window is given up: a keyframe still in the child is of no use
        self._started = value

    @property
    def ground_chain(self) -> bool:
        return self._ground

    # --- calls ----------------------------------------------------------------------------------------
    def start(self, *args: Any, **kwargs: Any) -> KfState:
        self.discard()
        value: KfState = self._call("start", args, kwargs)
        return value

    def add_initial_tracks(self, tracks: Any) -> None:
        self._call("add_initial_tracks", (tracks,), {})

    def add_keyframe(self, *args: Any) -> KfState:
        self.submit_keyframe(*args)
        return self.collect()

    def submit_keyframe(self, *args: Any) -> None:
        """Send a keyframe update (``Backend.add_keyframe``'s arguments); :meth:`collect` takes its state."""
        self.discard()
        self._send(("add_keyframe", args, {}, True))
        self._in_flight = True

    def ready(self) -> bool:
        """Whether the submitted keyframe's state can be collected without waiting."""
        return self._in_flight and self._conn.poll()

    def collect(self) -> KfState:
        """The submitted keyframe's smoothed state (waits for it); raises what the update raised."""
        assert self._in_flight, "no keyframe submitted"
        self._in_flight = False
        r = self._receive()
        self.last_cpu_s, self.last_wall_s = r.cpu_s, r.wall_s
        if r.error is not None:
            raise r.error
        value: KfState = r.value
        return value

    def discard(self) -> None:
        """Wait for, and drop, a submitted keyframe's reply (the window it belongs to is given up)."""
        if self._in_flight:
            self._in_flight = False
            with contextlib.suppress(BackendError):
                self._receive()

    def close(self) -> None:
        """Stop the child (idempotent)."""
        self._finalizer()

    def _call(self, method: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
        self._send((method, args, kwargs, True))
        r = self._receive()
        if r.error is not None:
            raise r.error
        return r.value

    def _send(self, msg: Any) -> None:
        try:
            self._conn.send(msg)
        except OSError:
            self._lost()

    def _receive(self) -> Reply:
        try:
            r: Reply = self._conn.recv()
        except (EOFError, OSError):
            self._lost()
        self._started, self.z_ground, self._ground = r.started, r.z_ground, r.ground_chain
        self.k, self.window_residual_px = r.k, r.window_residual_px
        return r

    def _lost(self) -> NoReturn:
        """The child is gone: start a new one and fail the call (the estimator resets)."""
        self._in_flight = False
        self._started = False
        self._finalizer()
        code = self._proc.returncode
        self.restarts += 1
        self._spawn()
        raise BackendError(f"the VIO back end process exited (code {code}); started again")


def _shutdown(conn: _Duplex, proc: subprocess.Popen[bytes]) -> None:
    """Ask the child to end, close the pipes, reap it (killed if it does not end within 5 s)."""
    if proc.poll() is None:
        with contextlib.suppress(OSError):
            conn.send(None)
    conn.close()
    try:
        proc.wait(timeout=5.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class _Duplex:
    """Two one-way connections as one."""

    def __init__(self, rx: Connection, tx: Connection) -> None:
        self.rx, self.tx = rx, tx

    def send(self, obj: Any) -> None:
        self.tx.send(obj)

    def recv(self) -> Any:
        return self.rx.recv()

    def poll(self) -> bool:
        return self.rx.poll()

    def close(self) -> None:
        self.rx.close()
        self.tx.close()


if __name__ == "__main__":
    # Ctrl-C and systemctl stop (SIGTERM to the whole group) are the parent's: a live run finishes its outputs,
    # and the child ends when its pipe closes (the parent's close, or its exit however it ends)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from runtime.vio import remote  # the module by its name: the replies' classes must pickle as runtime.vio.remote's

    remote.serve(remote._Duplex(Connection(int(sys.argv[1]), writable=False),
                                Connection(int(sys.argv[2]), readable=False)))

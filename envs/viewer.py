"""Windows and offscreen views of a running simulation, each on a thread of its own.

:class:`Viewer` is the window behind ``render_mode="human"``: a small MuJoCo viewer (a free
camera moved with the mouse, a text overlay, key and mouse callbacks) drawn by
``mujoco.MjvScene`` / ``mujoco.MjrContext`` into a GLFW window. One thread owns GLFW: every GLFW
call of the viewer - ``glfwInit``, the window, its events, rendering, ``glfwTerminate`` - runs on
the viewer's own thread, and at most one viewer owns GLFW at a time in a process. (MuJoCo's
``mujoco.viewer.launch_passive`` runs its window on a thread too, but initialises GLFW on the
caller's thread and registers ``glfwTerminate`` with ``atexit``: an X error on its thread went
to Xlib's default handler, which calls ``exit``, and the exit handlers then ran
``glfwTerminate`` on two threads at once - a segmentation fault or a process that never ends.)

Errors reach Python instead of ending the process:

* GLFW errors go to a callback that records them (:attr:`Viewer.errors`); an error while the
  window opens raises ``RuntimeError`` from the constructor, later ones are shown as a
  :class:`ViewerWarning` on the next :meth:`Viewer.sync`.
* X protocol errors go to an Xlib error handler (``XSetErrorHandler``, installed with ctypes the
  first time a viewer opens) that records them (:func:`x_errors`) and returns, where Xlib's
  default handler prints and calls ``exit``. (A lost connection to the display - an X *I/O*
  error - still ends the process: Xlib allows nothing else.)

Data flow: the thread that steps the simulation owns its ``MjData``; :meth:`sync` copies it
(``mj_copyData``, under :meth:`lock`) into a back buffer, which the view thread swaps with its
own front buffer before it builds a frame: a frame never mixes two states, and neither thread
waits for the other longer than a copy. Deformed meshes are either written into the model by
the stepping thread (under :meth:`lock`; ``meshes=`` of :meth:`sync` says which to upload), or
computed on the view thread from a snapshot the stepping thread took (``mesh_job=``), which
keeps a 1 kHz loop free of the render mesh's cost.

:class:`OffscreenView` has the same interface and draws with an offscreen
:class:`mujoco.Renderer` (``MUJOCO_GL=egl`` / ``osmesa``) on its own thread: headless tests and
recordings of a teleoperated session.

``close()`` of either is idempotent and returns within its timeout (the thread is joined with
a bound; a thread that does not end is reported, and left to the process's exit as a daemon).
"""

from __future__ import annotations

import atexit
import ctypes
import ctypes.util
import os
import sys
import threading
import time
import warnings
import weakref
from typing import Callable

import numpy as np

__all__ = ["Viewer", "OffscreenView", "ViewerWarning", "x_errors", "install_x_error_handler",
           "organ_mesh_job", "OrganSync"]


class ViewerWarning(RuntimeWarning):
    """A GLFW or X error the viewer recorded (the viewer may still be running)."""


# ---------------------------------------------------------------------------------------------
# X errors: recorded, not fatal
# ---------------------------------------------------------------------------------------------


class _XErrorEvent(ctypes.Structure):
    _fields_ = [("type", ctypes.c_int), ("display", ctypes.c_void_p),
                ("resourceid", ctypes.c_ulong), ("serial", ctypes.c_ulong),
                ("error_code", ctypes.c_ubyte), ("request_code", ctypes.c_ubyte),
                ("minor_code", ctypes.c_ubyte)]


_XERRORHANDLER = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.POINTER(_XErrorEvent))
_x_lock = threading.Lock()
_x_errors: list = []
_x_handler = None          # the ctypes callback (kept alive for the process's lifetime)
_x_previous = None


def _record_x_error(display, event):
    try:
        e = event.contents
        with _x_lock:
            if len(_x_errors) < 10_000:
                _x_errors.append({"error_code": int(e.error_code),
                                  "request_code": int(e.request_code),
                                  "minor_code": int(e.minor_code),
                                  "resourceid": int(e.resourceid), "serial": int(e.serial),
                                  "thread": threading.current_thread().name})
    except Exception:                                   # never let anything unwind into Xlib
        pass
    return 0


def install_x_error_handler() -> bool:
    """Make X protocol errors recorded (:func:`x_errors`) instead of fatal, for the process.

    Returns whether the handler is installed (False where there is no libX11, e.g. not Linux).
    Idempotent. GLFW swaps in its own handler around some of its calls and puts this one back.
    """
    global _x_handler, _x_previous
    if _x_handler is not None:
        return True
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("X11") or "libX11.so.6"
    try:
        xlib = ctypes.CDLL(name)
    except OSError:
        try:
            xlib = ctypes.CDLL("libX11.so.6")
        except OSError:
            return False
    xlib.XSetErrorHandler.restype = ctypes.c_void_p
    xlib.XSetErrorHandler.argtypes = [_XERRORHANDLER]
    handler = _XERRORHANDLER(_record_x_error)
    _x_previous = xlib.XSetErrorHandler(handler)
    _x_handler = (xlib, handler)
    return True


def x_errors() -> list:
    """The X errors recorded so far in this process (dicts: ``error_code``, ``request_code``,
    ``minor_code``, ``resourceid``, ``serial``, ``thread``)."""
    with _x_lock:
        return list(_x_errors)


# ---------------------------------------------------------------------------------------------
# the view threads
# ---------------------------------------------------------------------------------------------

#: Held by the thread that owns GLFW (at most one viewer at a time).
_GLFW_OWNER = threading.Lock()
_OWNER_FLAG = threading.Lock()
_LIVE: "weakref.WeakSet" = weakref.WeakSet()


@atexit.register
def _close_all():
    for v in list(_LIVE):
        try:
            v.close(timeout=2.0)
        except Exception:
            pass


def _lower_priority(nice: int) -> None:
    """Raise this thread's nice value by ``nice`` (Linux: per thread; threads it starts, such
    as a software GL's workers, inherit it): a physics loop sharing the cores goes first."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except (OSError, AttributeError):
        pass


class _ViewThread:
    """What :class:`Viewer` and :class:`OffscreenView` share: the copy of the data, the lock,
    the thread's life cycle."""

    _kind = "view"

    def __init__(self, model, *, fps: float, start_timeout: float, close_timeout: float,
                 nice: int = 0):
        import mujoco

        self.nice = int(nice)

        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be > 0, got {fps}")
        self.model = model
        self.fps = float(fps)
        self.close_timeout = float(close_timeout)
        self._data = mujoco.MjData(model)          # front: the view thread's own
        self._back = mujoco.MjData(model)          # back: written by sync()
        self._mesh_job = None
        self._lock = threading.RLock()
        self._dirty_meshes: set = set()
        self._synced = 0
        self._drawn_sync = -1
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._done = threading.Event()
        self._failure: BaseException | None = None
        self._errors: list = []
        self._warned = 0
        self._closed = False
        #: Frames drawn so far, and the wall time (s, ``perf_counter``) of each of the last 1000.
        self.frames = 0
        self.frame_times: list = []
        self._thread = threading.Thread(target=self._main, name=f"mjbem-{self._kind}", daemon=True)
        self._thread.start()
        if not self._ready.wait(start_timeout):
            self.close()
            raise RuntimeError(f"the {self._kind} did not open within {start_timeout} s")
        if self._failure is not None:
            self.close()
            raise RuntimeError(f"the {self._kind} could not open: {self._failure}"
                               + self._error_summary()) from self._failure
        _LIVE.add(self)

    # -- the stepping thread's side -------------------------------------------------------------

    def lock(self):
        """The lock the view holds while it reads its copy and the model's meshes; hold it to
        write a deformed mesh into the model (re-entrant)."""
        return self._lock

    def sync(self, data, *, meshes=(), mesh_job: Callable | None = None,
             blocking: bool = True) -> bool:
        """Copy ``data`` for the next frame. Cheap (one ``mj_copyData`` into a back buffer);
        never waits for a frame.

        Parameters
        ----------
        meshes : iterable of int
            Ids of meshes rewritten in the model (under :meth:`lock`) since the last sync, to
            upload to the view's GL context.
        mesh_job : callable, optional
            Deformed meshes computed on the view thread: ``mesh_job()`` runs there outside the
            lock and returns ``commit``, which runs under the lock and returns the ids of the
            meshes it wrote into the model (then uploaded). The frame drawing this ``data``
            draws its meshes (a newer job replaces one not yet run).
        blocking : bool
            False: give up at once (return False, nothing copied) when the view holds its lock
            - for a loop that must not wait (the view holds it for a copy or an upload).

        Returns
        -------
        bool
            Whether ``data`` was copied.
        """
        import mujoco

        if not self._lock.acquire(blocking):
            return False
        try:
            mujoco.mj_copyData(self._back, self.model, data)
            self._dirty_meshes.update(int(m) for m in meshes)
            if mesh_job is not None:
                self._mesh_job = mesh_job
            self._synced += 1
        finally:
            self._lock.release()
        self._warn_new_errors()
        return True

    def is_running(self) -> bool:
        """Whether the view thread is alive and drawing (False once closed, after the window
        was closed by the user, or after an error ended it)."""
        return self._thread.is_alive() and not self._stop.is_set() and self._failure is None

    @property
    def errors(self) -> list:
        """GLFW errors (``(code, description)``) and exceptions the view thread recorded, with
        the process's X errors (:func:`x_errors`) as ``("X", dict)``."""
        with self._lock:
            own = list(self._errors)
        return own + [("X", e) for e in x_errors()]

    @property
    def failure(self) -> BaseException | None:
        """The exception that ended the view thread, if one did."""
        return self._failure

    def close(self, timeout: float | None = None) -> bool:
        """Stop the view and join its thread (at most ``timeout`` s, default
        :attr:`close_timeout`). Idempotent. Returns whether the thread has ended."""
        self._stop.set()
        t = self.close_timeout if timeout is None else float(timeout)
        if self._thread is not threading.current_thread():
            self._thread.join(t)
        ended = not self._thread.is_alive()
        if not self._closed:
            self._closed = True
            _LIVE.discard(self)
            if not ended:
                warnings.warn(f"the {self._kind} thread did not end within {t} s; it is left to "
                              "the process's exit", ViewerWarning, stacklevel=2)
        return ended

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _warn_new_errors(self):
        if len(self._errors) + len(_x_errors) <= self._warned:      # cheap: no lock
            return
        errs = self.errors
        if len(errs) > self._warned:
            new = errs[self._warned:]
            self._warned = len(errs)
            warnings.warn(f"{self._kind}: {len(new)} error(s) recorded: {new[:3]}", ViewerWarning,
                          stacklevel=3)

    def _error_summary(self) -> str:
        errs = self.errors
        return f" (recorded: {errs[:5]})" if errs else ""

    def _record(self, what):
        with self._lock:
            if len(self._errors) < 10_000:
                self._errors.append(what)

    # -- the view thread --------------------------------------------------------------------------

    def _main(self):
        raise NotImplementedError

    def _pace(self, t0: float) -> None:
        now = time.perf_counter()
        self.frames += 1
        self.frame_times.append(now)
        if len(self.frame_times) > 1000:
            del self.frame_times[:500]
        self._stop.wait(max(0.0, 1.0 / self.fps - (now - t0)))

    def _swap(self, upload: Callable):
        """View thread: take the latest synced state (swap the buffers), run its mesh job
        (outside the lock), commit and upload the meshes. Returns the sync count drawn."""
        with self._lock:
            if self._synced != self._drawn_sync:
                self._data, self._back = self._back, self._data
                self._drawn_sync = self._synced
            job, self._mesh_job = self._mesh_job, None
        commit = job() if job is not None else None
        with self._lock:
            if commit is not None:
                self._dirty_meshes.update(int(m) for m in commit())
            for mid in self._dirty_meshes:
                upload(mid)
            self._dirty_meshes.clear()
        return self._drawn_sync

    def _take(self, scene, opt, pert, cam, upload: Callable) -> None:
        """The latest state (:meth:`_swap`) into the scene."""
        import mujoco

        self._swap(upload)
        with self._lock:                       # the model's fields are shared
            mujoco.mjv_updateScene(self.model, self._data, opt, pert, cam,
                                   mujoco.mjtCatBit.mjCAT_ALL, scene)

    def frame_rate(self) -> float:
        """Frames per second over the last frames drawn (0 before two frames)."""
        ts = self.frame_times[-200:]
        return (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else 0.0


class Viewer(_ViewThread):
    """A window showing a simulation, drawn on a thread that owns GLFW (module docs).

    Parameters
    ----------
    model : mujoco.MjModel
        Shared with the stepping thread (read by the view; meshes written under :meth:`lock`).
    title : str
    width, height : int
        Window size (pixels).
    fps : float
        Frames drawn per second at most (the view never waits for :meth:`sync`).
    camera : str or int, optional
        Start from this model camera's viewpoint (a free camera looking where it looks);
        default MuJoCo's free camera framing the model.
    key_callback : callable, optional
        ``key_callback(keycode)`` (a GLFW key code) on each key press and repeat, called on the
        view thread. Escape closes the window.
    mouse_callback : callable, optional
        ``mouse_callback(dx, dy, button, mods) -> bool`` on mouse drags (pixels; ``button``
        0 left, 1 right, 2 middle; ``mods`` GLFW modifier bits), on the view thread; returning
        True keeps the camera still (the drag was the callback's).
    visible : bool
        Show the window (False: a hidden window, for tests).
    nice : int
        Added to the view thread's nice value (Linux; inherited by the threads it starts, such
        as a software renderer's): a physics loop sharing the cores gets them first. 0: as is.
    start_timeout, close_timeout : float
        Seconds to wait for the window to open (``RuntimeError`` after) and for the thread to end
        in :meth:`close`.

    Raises
    ------
    RuntimeError
        Where GLFW cannot open a window (no display, GLFW error: its message is included), or
        another viewer still owns GLFW in this process.
    """

    _kind = "viewer"
    MAX_GEOM = 10_000

    def __init__(self, model, *, title: str = "mjbem", width: int = 960, height: int = 720,
                 fps: float = 60.0, camera=None, key_callback: Callable | None = None,
                 mouse_callback: Callable | None = None, visible: bool = True,
                 nice: int = 5, start_timeout: float = 30.0, close_timeout: float = 5.0):
        self.title = str(title)
        self.size = (int(width), int(height))
        self.camera = camera
        self.key_callback = key_callback
        self.mouse_callback = mouse_callback
        self.visible = bool(visible)
        self._texts: tuple = ()
        self._capture = None
        if not _GLFW_OWNER.acquire(timeout=close_timeout):
            raise RuntimeError("another viewer still owns GLFW in this process (close it first; "
                               "one viewer at a time)")
        self._owns = True
        try:
            super().__init__(model, fps=fps, start_timeout=start_timeout,
                             close_timeout=close_timeout, nice=nice)
        except BaseException:
            if not hasattr(self, "_thread"):         # the thread never started: release here
                self._release_owner()
            raise

    def _release_owner(self):
        with _OWNER_FLAG:
            owns, self._owns = self._owns, False
        if owns:
            _GLFW_OWNER.release()

    def capture(self, timeout: float = 10.0):
        """The next frame the window shows, as RGB ``(height, width, 3)`` uint8 (read back on the
        viewer's thread), or None if none was drawn within ``timeout`` s."""
        req = [threading.Event(), None]
        self._capture = req
        if not req[0].wait(timeout):
            return None
        return req[1]

    def set_overlay(self, *texts) -> None:
        """Text drawn over the scene: ``(gridpos, left, right)`` triples (``gridpos`` a
        ``mujoco.mjtGridPos``, None for the top left), or a single ``(left, right)`` pair."""
        out = []
        if len(texts) == 2 and all(isinstance(t, str) for t in texts):
            texts = ((None, texts[0], texts[1]),)
        for gridpos, left, right in texts:
            out.append((gridpos, str(left), str(right)))
        with self._lock:
            self._texts = tuple(out)

    # -- the view thread --------------------------------------------------------------------------

    def _main(self):
        import glfw
        import mujoco

        win = ctx = None
        try:
            _lower_priority(self.nice)
            install_x_error_handler()
            glfw.set_error_callback(lambda code, desc: self._record(
                (int(code), desc.decode(errors="replace") if isinstance(desc, bytes) else str(desc))))
            if not glfw.init():
                raise RuntimeError("glfwInit failed" + self._error_summary())
            try:
                glfw.window_hint(glfw.VISIBLE, glfw.TRUE if self.visible else glfw.FALSE)
                glfw.window_hint(glfw.SAMPLES, 4)
                win = glfw.create_window(self.size[0], self.size[1], self.title, None, None)
                if not win:
                    raise RuntimeError("glfwCreateWindow failed" + self._error_summary())
                glfw.make_context_current(win)
                glfw.swap_interval(0)
                scene = mujoco.MjvScene(self.model, maxgeom=self.MAX_GEOM)
                ctx = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150)
                cam, opt, pert = mujoco.MjvCamera(), mujoco.MjvOption(), mujoco.MjvPerturb()
                self._start_camera(cam)
                self._install_callbacks(win, cam)
                self._ready.set()
                upload = lambda mid: mujoco.mjr_uploadMesh(self.model, ctx, mid)  # noqa: E731
                while not self._stop.is_set():
                    t0 = time.perf_counter()
                    glfw.poll_events()
                    if glfw.window_should_close(win):
                        break
                    self._take(scene, opt, pert, cam, upload)
                    with self._lock:
                        texts = self._texts
                    w, h = glfw.get_framebuffer_size(win)
                    viewport = mujoco.MjrRect(0, 0, w, h)
                    mujoco.mjr_render(viewport, scene, ctx)
                    for gridpos, left, right in texts:
                        mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL,
                                           mujoco.mjtGridPos.mjGRID_TOPLEFT if gridpos is None
                                           else gridpos, viewport, left, right, ctx)
                    if self._capture is not None:
                        rgb = np.empty((h, w, 3), np.uint8)
                        mujoco.mjr_readPixels(rgb, None, viewport, ctx)
                        self._capture[1] = np.flipud(rgb)
                        self._capture[0].set()
                        self._capture = None
                    glfw.swap_buffers(win)
                    self._pace(t0)
            finally:
                if ctx is not None:
                    ctx.free()                       # GL objects freed with the context current
                    del ctx
                if win:
                    glfw.destroy_window(win)
                glfw.terminate()
                glfw.set_error_callback(None)        # drop the callback's reference to us
        except BaseException as e:                   # reported to the caller, not raised here
            self._failure = e
            self._record(("exception", repr(e)))
        finally:
            self._stop.set()
            self._ready.set()
            self._release_owner()
            self._done.set()

    def _start_camera(self, cam) -> None:
        import mujoco

        mujoco.mjv_defaultFreeCamera(self.model, cam)
        if self.camera is None:
            return
        cid = (self.camera if isinstance(self.camera, (int, np.integer)) else
               mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, str(self.camera)))
        if cid < 0:
            return
        d = mujoco.MjData(self.model)
        with self._lock:
            mujoco.mj_copyData(d, self.model, self._data)
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        pos = d.cam_xpos[cid]
        fwd = -d.cam_xmat[cid].reshape(3, 3)[:, 2]
        dist = float(max(self.model.stat.extent * 0.5, 1e-3))
        cam.lookat[:] = pos + dist * fwd
        cam.distance = dist
        cam.azimuth = float(np.degrees(np.arctan2(fwd[1], fwd[0])))
        cam.elevation = float(np.degrees(np.arcsin(np.clip(fwd[2], -1, 1))))

    def _install_callbacks(self, win, cam) -> None:
        import glfw
        import mujoco

        state = {"x": 0.0, "y": 0.0, "buttons": [False, False, False], "mods": 0}

        def on_key(window, key, scancode, action, mods):
            if action not in (glfw.PRESS, glfw.REPEAT):
                return
            if key == glfw.KEY_ESCAPE:
                glfw.set_window_should_close(window, True)
                return
            if self.key_callback is not None:
                try:
                    self.key_callback(key)
                except Exception as e:               # a callback's error must not end the loop
                    self._record(("key_callback", repr(e)))

        def on_button(window, button, action, mods):
            if 0 <= button < 3:
                state["buttons"][button] = action == glfw.PRESS
            state["mods"] = mods
            state["x"], state["y"] = glfw.get_cursor_pos(window)

        def on_move(window, x, y):
            dx, dy = x - state["x"], y - state["y"]
            state["x"], state["y"] = x, y
            b = state["buttons"]
            if not any(b):
                return
            button = 0 if b[0] else (1 if b[1] else 2)
            if self.mouse_callback is not None:
                try:
                    if self.mouse_callback(dx, dy, button, state["mods"]):
                        return
                except Exception as e:
                    self._record(("mouse_callback", repr(e)))
                    return
            h = max(1, glfw.get_window_size(window)[1])
            shift = bool(state["mods"] & glfw.MOD_SHIFT)
            if button == 0:
                action = mujoco.mjtMouse.mjMOUSE_ROTATE_H if shift else mujoco.mjtMouse.mjMOUSE_ROTATE_V
            elif button == 1:
                action = mujoco.mjtMouse.mjMOUSE_MOVE_H if shift else mujoco.mjtMouse.mjMOUSE_MOVE_V
            else:
                action = mujoco.mjtMouse.mjMOUSE_ZOOM
            mujoco.mjv_moveCamera(self.model, action, dx / h, dy / h, cam)

        def on_scroll(window, xoff, yoff):
            mujoco.mjv_moveCamera(self.model, mujoco.mjtMouse.mjMOUSE_ZOOM, 0.0, -0.05 * yoff, cam)

        glfw.set_key_callback(win, on_key)
        glfw.set_mouse_button_callback(win, on_button)
        glfw.set_cursor_pos_callback(win, on_move)
        glfw.set_scroll_callback(win, on_scroll)

    def close(self, timeout: float | None = None) -> bool:
        """Close the window and end the viewer's thread (at most ``timeout`` s, default
        :attr:`close_timeout`). Idempotent; returns whether the thread has ended."""
        return super().close(timeout)


class OffscreenView(_ViewThread):
    """:class:`Viewer`'s interface, drawn offscreen by a :class:`mujoco.Renderer` owned by its own
    thread (``MUJOCO_GL=egl`` or ``osmesa``).

    Parameters
    ----------
    model : mujoco.MjModel
    width, height : int
        Frame size (pixels); at most the model's offscreen buffer (enlarged here if needed,
        before the thread starts).
    fps : float
        Frames per second at most.
    camera : str or int, optional
        The model camera drawn (default MuJoCo's free camera).
    on_frame : callable, optional
        ``on_frame(rgb (height, width, 3) uint8, data, synced: int)`` after each frame, on the
        view thread: ``data`` is the state drawn (the view's own copy: read it during the
        call only), ``synced`` how many :meth:`sync` calls the frame includes.
    keep_last : bool
        Keep the last frame (:meth:`last_frame`).
    nice : int
        As :class:`Viewer`.
    """

    _kind = "offscreen view"

    def __init__(self, model, *, width: int = 320, height: int = 240, fps: float = 30.0,
                 camera=None, on_frame: Callable | None = None, keep_last: bool = True,
                 nice: int = 5, start_timeout: float = 30.0, close_timeout: float = 5.0):
        g = model.vis.global_
        g.offwidth, g.offheight = max(int(g.offwidth), int(width)), max(int(g.offheight), int(height))
        self.size = (int(width), int(height))
        self.camera = camera
        self.on_frame = on_frame
        self.keep_last = bool(keep_last)
        self._last = None
        super().__init__(model, fps=fps, start_timeout=start_timeout, close_timeout=close_timeout,
                         nice=nice)

    def last_frame(self):
        """The last frame drawn (a copy), or None."""
        with self._lock:
            return None if self._last is None else self._last.copy()

    def _main(self):
        import mujoco

        r = None
        try:
            _lower_priority(self.nice)
            r = mujoco.Renderer(self.model, self.size[1], self.size[0])
            self._ready.set()
            ctx = r._mjr_context
            upload = lambda mid: mujoco.mjr_uploadMesh(self.model, ctx, mid)  # noqa: E731
            cam = self.camera if self.camera is not None else -1
            while not self._stop.is_set():
                t0 = time.perf_counter()
                synced = self._swap(upload)
                with self._lock:
                    r.update_scene(self._data, camera=cam)
                rgb = r.render()
                if self.keep_last:
                    with self._lock:
                        self._last = rgb.copy()
                if self.on_frame is not None:
                    try:
                        self.on_frame(rgb, self._data, synced)
                    except Exception as e:
                        self._record(("on_frame", repr(e)))
                self._pace(t0)
        except BaseException as e:
            self._failure = e
            self._record(("exception", repr(e)))
        finally:
            if r is not None:
                r.close()
                del r
            self._stop.set()
            self._ready.set()
            self._done.set()


def glfw_backend() -> bool:
    """Whether ``MUJOCO_GL`` leaves MuJoCo on GLFW (unset or ``glfw``)."""
    return os.environ.get("MUJOCO_GL", "glfw").lower() == "glfw"


def organ_mesh_job(plugin, versions: dict):
    """A :meth:`mjbem.envs.viewer.Viewer.sync` ``mesh_job`` for the organs whose particles
    moved since ``versions`` (updated here): :meth:`mjbem.plugin.scene.ScenePlugin.render_snapshot`
    (a copy of their particle positions now, on the stepping thread; the job computes the
    deformed render meshes on the view thread and commits them under the view's lock).
    None when no organ moved."""
    return plugin.render_snapshot(versions)


class OrganSync:
    """Hands a view the state of a scene with deformable organs, from the stepping thread.

    Each :meth:`__call__` takes a cheap snapshot of the organs that moved
    (:func:`organ_mesh_job`) and a copy of the data; the render meshes are computed and
    uploaded on the view's thread. With ``blocking=False`` it never waits for the view (a
    sync the view's lock refuses is dropped; the next call snapshots again, so a frame's
    meshes always match its data).

    Parameters
    ----------
    plugin : mjbem.plugin.scene.ScenePlugin
    view : Viewer or OffscreenView
    """

    def __init__(self, plugin, view):
        self.plugin, self.view = plugin, view
        self._versions: dict = {}
        #: Syncs refused by the view's lock (non-blocking calls).
        self.skipped = 0
        with view.lock():                          # fix the render transforms, first meshes
            plugin.update_render_mesh(None)

    def __call__(self, data, *, blocking: bool = True) -> bool:
        """Sync ``data`` and the organs; returns whether the view took it."""
        v = self.view
        if v is None or not v.is_running():
            return False
        before = dict(self._versions)
        job = organ_mesh_job(self.plugin, self._versions)
        if v.sync(data, mesh_job=job, blocking=blocking):
            return True
        self._versions = before                    # not taken: snapshot again next time
        self.skipped += 1
        return False

"""Which offscreen OpenGL backend MuJoCo renders the twin's camera with.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported. A user's choice (``MUJOCO_GL``, or
``PYOPENGL_PLATFORM`` alone) is kept. Otherwise, on a machine without a display, the first backend
that opens a context wins: EGL (a GPU, or Mesa's software device from Debian's ``libegl-mesa0``:
rendering on the CPU), then OSMesa (Debian's ``libosmesa6``). The probes go through ``ctypes`` and
create, then free, a real context, without importing MuJoCo or PyOpenGL, whose choices are fixed at
import. The choice is written to ``os.environ`` so that worker processes inherit it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

#: what the error and the tests' skip reason tell a user to install
INSTALL_HINT = ("install Debian's libegl-mesa0 (EGL, Mesa's software device) or libosmesa6 (OSMesa): "
                "apt-get install libegl-mesa0 libosmesa6")

_EGL_DEFAULT_DISPLAY = 0
_EGL_PLATFORM_DEVICE_EXT = 0x313F
_EGL_NONE = 0x3038
_EGL_SURFACE_TYPE = 0x3033
_EGL_PBUFFER_BIT = 0x0001
_EGL_RENDERABLE_TYPE = 0x3040
_EGL_OPENGL_BIT = 0x0008
_EGL_OPENGL_API = 0x30A2

_chosen: str | None = None


def _load(name: str, fallback: str) -> ctypes.CDLL | None:
    for candidate in (ctypes.util.find_library(name), fallback):
        if candidate:
            try:
                return ctypes.CDLL(candidate)
            except OSError:
                continue
    return None


def _egl_displays(egl: ctypes.CDLL) -> list[int]:
    """The displays MuJoCo's EGL backend tries: each enumerated device's, else the default display."""
    egl.eglGetProcAddress.restype = ctypes.c_void_p
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    query = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
    platform = egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
    displays: list[int] = []
    if query and platform:
        query_devices = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p),
                                         ctypes.POINTER(ctypes.c_int))(query)
        get_display = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p)(platform)
        devices = (ctypes.c_void_p * 16)()
        count = ctypes.c_int(0)
        if query_devices(16, devices, ctypes.byref(count)):
            for i in range(count.value):
                display = get_display(_EGL_PLATFORM_DEVICE_EXT, devices[i], None)
                if display:
                    displays.append(display)
    if not displays:
        egl.eglGetDisplay.restype = ctypes.c_void_p
        default = egl.eglGetDisplay(ctypes.c_void_p(_EGL_DEFAULT_DISPLAY))
        if default:
            displays.append(default)
    return displays


def egl_works() -> bool:
    """True when EGL opens an OpenGL context for a pbuffer on some display (as MuJoCo's EGL backend needs)."""
    egl = _load("EGL", "libEGL.so.1")
    if egl is None:
        return False
    try:
        egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int)]
        egl.eglChooseConfig.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_void_p),
                                        ctypes.c_int, ctypes.POINTER(ctypes.c_int)]
        egl.eglCreateContext.restype = ctypes.c_void_p
        egl.eglCreateContext.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        egl.eglDestroyContext.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        attributes = (ctypes.c_int * 5)(_EGL_SURFACE_TYPE, _EGL_PBUFFER_BIT, _EGL_RENDERABLE_TYPE, _EGL_OPENGL_BIT,
                                        _EGL_NONE)
        for display in _egl_displays(egl):
            major, minor = ctypes.c_int(0), ctypes.c_int(0)
            # The display is left initialised: EGL displays are per-process singletons, and terminating
            # one would pull it from under a MuJoCo renderer already using it.
            if not egl.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)):
                continue
            config = ctypes.c_void_p()
            found = ctypes.c_int(0)
            if not (egl.eglChooseConfig(display, attributes, ctypes.byref(config), 1, ctypes.byref(found))
                    and found.value > 0 and egl.eglBindAPI(_EGL_OPENGL_API)):
                continue
            context = egl.eglCreateContext(display, config, None, None)
            if context:
                egl.eglDestroyContext(display, context)
                return True
    except (AttributeError, OSError):  # a library without the entry points MuJoCo needs
        return False
    return False


def osmesa_works() -> bool:
    """True when the OSMesa library is present with the entry point MuJoCo's OSMesa backend calls."""
    osmesa = _load("OSMesa", "libOSMesa.so.8")
    return osmesa is not None and hasattr(osmesa, "OSMesaCreateContextExt")


def choose_backend() -> str:
    """Set ``MUJOCO_GL`` (unless the user did) to a backend that renders here; returns the choice
    ("" when none opens: MuJoCo's own default then fails with :data:`INSTALL_HINT` in the error)."""
    global _chosen
    if "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    if _chosen is not None:
        return _chosen
    platform = os.environ.get("PYOPENGL_PLATFORM", "").lower()
    if platform in ("egl", "osmesa"):
        choice = platform
    elif os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        choice = ""  # a desktop: MuJoCo's own default (GLFW) works
    elif egl_works():
        choice = "egl"
    elif osmesa_works():
        choice = "osmesa"
    else:
        choice = ""
    if choice:
        os.environ["MUJOCO_GL"] = choice
    _chosen = choice
    return choice

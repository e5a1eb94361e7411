"""The MuJoCo head: a servo-realistic model of the pan/tilt/roll neck, an in-process
head-driver backend, the physics behind the virtual Dynamixel bus, offscreen rendering and
``headsync sim`` playback.

MuJoCo reads ``MUJOCO_GL`` once, when it is first imported, so the choice of the offscreen
GL backend is made here, before any submodule imports mujoco: the user's ``MUJOCO_GL`` if set,
else EGL when an EGL display initialises (headless GPU or Mesa), else OSMesa (software).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys

log = logging.getLogger(__name__)
# PyOpenGL announces at INFO that its optional C accelerator is missing; that is not news.
logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)


EGL_PLATFORM_DEVICE_EXT = 0x313F


def _egl_works() -> bool:
    """True if an EGL device display initialises, the way MuJoCo's EGL backend opens one
    (EGL_EXT_device_enumeration + EGL_EXT_platform_device); cheap, creates no GL context."""
    name = ctypes.util.find_library("EGL") or "libEGL.so.1"
    try:
        egl = ctypes.CDLL(name)
        egl.eglGetProcAddress.restype = ctypes.c_void_p
        egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        query_ptr = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
        display_ptr = egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
    except (OSError, AttributeError):
        return False
    if not query_ptr or not display_ptr:
        return False
    query = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p),
                             ctypes.POINTER(ctypes.c_int))(query_ptr)
    get_display = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p,
                                   ctypes.c_void_p)(display_ptr)
    egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    egl.eglTerminate.argtypes = [ctypes.c_void_p]
    devices = (ctypes.c_void_p * 8)()
    count = ctypes.c_int(0)
    if not query(8, devices, ctypes.byref(count)) or count.value < 1:
        return False
    for i in range(count.value):
        display = get_display(EGL_PLATFORM_DEVICE_EXT, devices[i], None)
        if not display:
            continue
        major, minor = ctypes.c_int(), ctypes.c_int()
        if egl.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)):
            egl.eglTerminate(display)
            return True
    return False


def select_gl_backend() -> str:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) for headless rendering; return it.

    Has no effect on a process that imported mujoco already (its backend is fixed then).
    """
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        return chosen
    if "mujoco" in sys.modules:
        return os.environ.get("MUJOCO_GL", "")
    chosen = "egl" if _egl_works() else "osmesa"
    if chosen == "osmesa":
        log.info("EGL is not available; rendering with OSMesa (software, slower)")
    os.environ["MUJOCO_GL"] = chosen
    os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    return chosen


GL_BACKEND = select_gl_backend()

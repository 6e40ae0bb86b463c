"""Keeping a thread's alternate signal stack valid across calls into native engines.

OpenVINO's CPU plugin gives the thread that compiles a model a new alternate signal stack
(``sigaltstack``) and, when that compiled model is destroyed, unmaps it, putting the previous
stack back only if its own is still the current one. Compiled models destroyed in another order
than they were made (a tracker's two graphs, two backends) therefore leave the thread pointing
at an unmapped stack. Python installs its signal handlers to run on the alternate stack, so the
next signal with a Python handler (SIGCHLD once a PyTorch DataLoader has run, SIGINT or SIGTERM
of a stop request) kills the process with SIGSEGV, and nothing reports it: the kernel cannot
write the signal frame, so no handler runs (faulthandler included).

:func:`signal_stack_kept` puts the thread's own stack back after such a call, so the engine's
stack is never the current one and its unmapping touches nothing in use.
"""

from __future__ import annotations

import contextlib
import ctypes
import sys
import threading
from typing import Dict, Optional

_SS_DISABLE = 2  # Linux, every architecture
# stacks this module installed, kept alive for their thread (keyed by thread id)
_owned: Dict[int, ctypes.Array] = {}


class _Stack(ctypes.Structure):
    _fields_ = [("ss_sp", ctypes.c_void_p), ("ss_flags", ctypes.c_int), ("ss_size", ctypes.c_size_t)]


def _libc():
    """The C library's ``sigaltstack`` (Linux only), or None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        function = ctypes.CDLL(None, use_errno=True).sigaltstack
    except (OSError, AttributeError):
        return None
    function.argtypes = [ctypes.POINTER(_Stack), ctypes.POINTER(_Stack)]
    function.restype = ctypes.c_int
    return function


_sigaltstack = _libc()


def current_signal_stack() -> Optional[_Stack]:
    """The calling thread's alternate signal stack (``ss_sp``, ``ss_flags``, ``ss_size``); None
    where it cannot be read (not Linux)."""
    if _sigaltstack is None:
        return None
    stack = _Stack()
    return stack if _sigaltstack(None, ctypes.byref(stack)) == 0 else None


@contextlib.contextmanager
def signal_stack_kept():
    """Run the block, then give the calling thread back the alternate signal stack it had before,
    if the block replaced it. Where the block's stack was larger than the one before (the plugin
    sizes it for the CPU's largest signal frame, AMX's), the thread gets a stack of that larger
    size that this module owns for the thread's life instead."""
    before = current_signal_stack()
    try:
        yield
    finally:
        after = current_signal_stack()
        if before is not None and after is not None and (after.ss_sp, after.ss_size) != (before.ss_sp, before.ss_size):
            _install(before, after)


def _install(before: _Stack, after: _Stack) -> None:
    restore, buffer = before, None
    if not before.ss_flags & _SS_DISABLE and not after.ss_flags & _SS_DISABLE and before.ss_size < after.ss_size:
        buffer = ctypes.create_string_buffer(after.ss_size)
        restore = _Stack(ctypes.addressof(buffer), 0, after.ss_size)
    if _sigaltstack(ctypes.byref(restore), None) == 0 and buffer is not None:
        _owned[threading.get_ident()] = buffer  # after the switch: a stack replaced here is no longer in use

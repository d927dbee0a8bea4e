"""Errors of the hardware edge, and the lazy import of the vendor SDKs.

Two families:

- :class:`HardwareError` (a ``RuntimeError``): a device or its SDK reported a
  failure (:class:`XArmError`, :class:`RealSenseError`).
- :class:`SafetyError` (a ``RuntimeError``): the safety layer refused to go on
  (:class:`UnsafeCommandError`, :class:`WatchdogTripped`).

:class:`MissingExtraError` (an ``ImportError``) says which optional extra to
install when a vendor SDK is absent.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from geoservo.errors import FileFormatError


class MissingExtraError(ImportError):
    """A vendor SDK needed by a backend is not installed.

    The message is one line naming the extra to install, e.g.
    ``the xArm backend needs the 'xarm' extra: pip install 'geoservo[xarm]'``.

    Attributes:
        extra: name of the ``geoservo`` optional extra that provides the SDK.
        component: the part of geoservo that needs it.
    """

    def __init__(self, component: str, extra: str, module: str, detail: str = "") -> None:
        self.extra = extra
        self.component = component
        msg = f"{component} needs the '{extra}' extra: pip install 'geoservo[{extra}]'"
        if detail:
            msg += f" ({detail})"
        super().__init__(msg, name=module)


def require_extra(module: str, component: str, extra: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtraError` naming ``extra``.

    A module that is absent (or blocked with ``sys.modules[name] = None``)
    gives the plain one-line message; a module that is installed but fails to
    import (e.g. ``pyrealsense2`` without ``libusb``) gives the same message
    with the underlying reason appended, chained to the original error.
    """
    top = module.split(".")[0]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name in (module, top) or exc.name is None:
            raise MissingExtraError(component, extra, module) from None
        raise MissingExtraError(
            component, extra, module, f"{module} is installed but failed to import: {exc}"
        ) from exc
    except ImportError as exc:
        raise MissingExtraError(
            component, extra, module, f"{module} is installed but failed to import: {exc}"
        ) from exc


class HardwareError(RuntimeError):
    """A device or its SDK reported a failure."""


class XArmError(HardwareError):
    """An xArm SDK call returned a non-zero code (or raised).

    Attributes:
        call: the SDK call that failed, e.g. ``"set_mode(5)"``.
        code: the SDK's API return code (``None`` if the call raised).
        error_code: the controller error code read after the failure (``None`` if unknown).
        warn_code: the controller warn code read after the failure (``None`` if unknown).
        hint: what to check or do next.
    """

    def __init__(
        self,
        call: str,
        code: int | None,
        error_code: int | None = None,
        warn_code: int | None = None,
        hint: str = "",
        detail: str = "",
    ) -> None:
        self.call = call
        self.code = code
        self.error_code = error_code
        self.warn_code = warn_code
        self.hint = hint
        parts = [f"xArm call {call} failed"]
        if code is not None:
            parts[0] += f" with code {code}"
        if detail:
            parts.append(detail)
        if error_code is not None or warn_code is not None:
            parts.append(f"controller error_code={error_code}, warn_code={warn_code}")
        msg = "; ".join(parts)
        if hint:
            msg += f". Hint: {hint}"
        super().__init__(msg)


class RealSenseError(HardwareError):
    """The RealSense SDK failed to start a stream or delivered an unusable frame."""


class NotConnectedError(HardwareError, AttributeError):
    """A device property that is known only once connected was read before ``connect()``.

    Also an ``AttributeError``, so that ``isinstance(camera, DepthCamera)``
    (a runtime protocol check, which probes the attributes) works before connecting.
    """


#: A recorded depth file is missing a key or holds arrays of the wrong shape (the one file
#: error type, :class:`geoservo.errors.FileFormatError`).
RecordingError = FileFormatError


class EndOfRecording(EOFError):  # noqa: N818 (reads as an event, like StopIteration)
    """A non-looping replay camera has played its last frame."""


class SafetyError(RuntimeError):
    """The safety layer refused to continue; the arm has been (or must be) stopped."""


class UnsafeCommandError(SafetyError):
    """A command was refused: non-finite entries or a wrong shape."""


class WatchdogTripped(SafetyError):  # noqa: N818 (the name the project uses)
    """A watchdog expired: a data stream went stale or the loop overran its period.

    Attributes:
        watchdog: the name of the watchdog that tripped (``"depth watchdog"``,
            ``"loop-period watchdog"``; empty if not told).
    """

    def __init__(self, message: str, watchdog: str = "") -> None:
        super().__init__(message)
        self.watchdog = watchdog

"""An emulated xArm6 controller that speaks the xArm SDK's TCP protocol.

``geoservo xarm-emulator`` (:mod:`geoservo.emulator.cli`) serves it; tests run
the real ``xarm-python-sdk`` against it. :mod:`~geoservo.emulator.protocol` is
the wire format, :mod:`~geoservo.emulator.controller` the controller's state
machine, :mod:`~geoservo.emulator.server` the sockets, rates and faults.
"""

from geoservo.emulator.controller import ControllerSettings, EmulatedController
from geoservo.emulator.server import FAULTS, ScheduledFault, XArmEmulator

__all__ = ["FAULTS", "ControllerSettings", "EmulatedController", "ScheduledFault", "XArmEmulator"]

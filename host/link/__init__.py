"""Serial link to the tag array board (MSP430 firmware): framing, configuration, the pyserial client."""

from polo.link.client import BoardCommandError, BoardLink
from polo.link.config import BoardStatus, FirmwareInfo, SlotConfig, SlotConfigError

__all__ = ["BoardCommandError", "BoardLink", "BoardStatus", "FirmwareInfo", "SlotConfig", "SlotConfigError"]

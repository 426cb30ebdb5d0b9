"""Serial link to the tag array board (MSP430 firmware)."""

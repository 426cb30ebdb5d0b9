"""The radio side of POLO: sample sources, front end, tag-reply decoding, TCE and the loopback emulator."""

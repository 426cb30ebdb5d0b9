"""Reader control over LLRP: the client (`polo.reader.llrp`), find-then-select (`polo.reader.select`) and LLRP's
binary framing for the emulated reader (`polo.reader.wire`)."""

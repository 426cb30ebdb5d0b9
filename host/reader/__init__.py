"""Reader control over LLRP: the client (`polo.reader.llrp`), find-then-select (`polo.reader.select`), the
survey and selection around a run (`polo.reader.control`) and a reader's tag reports as a stream
(`polo.reader.reports`). LLRP's framing is `polo.protocol.llrp_wire`, shared with the emulated reader."""

__all__ = ["control", "llrp", "reports", "select"]

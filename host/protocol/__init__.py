"""What a reader says and how it says it, shared by the host and the emulated reader: LLRP's binary framing
(`polo.protocol.llrp_wire`), Impinj's extension units (`polo.protocol.impinj`) and the phase-report record
(`polo.protocol.phase_reports`). Neither side's application code is imported here."""

__all__ = ["impinj", "llrp_wire", "phase_reports"]

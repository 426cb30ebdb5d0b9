"""What a reader says and how it says it, shared by the host and the emulated reader: LLRP's binary framing
(`polo.protocol.llrp_wire`), Impinj's extension units (`polo.protocol.impinj`), the phase-report record
(`polo.protocol.phase_reports`), and the JSON Lines walk every reader of polo's line files shares
(`polo.protocol.json_lines`). Neither side's application code is imported here."""

__all__ = ["impinj", "json_lines", "llrp_wire", "phase_reports"]

"""The paper's representation diagnostics as pure functions over tensors (PROTOCOL.md 2-6)."""

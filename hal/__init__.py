"""Hardware abstraction layer: CAN bus opening, DBC-compiled codecs, device classes."""

"""Wire and data formats: the authenticated wave packet and the RTT trace formats (ping, fping, irtt,
canonical CSV). Bytes and text in, typed values out; imports only ``common.errors``/``common.units``."""

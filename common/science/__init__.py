"""Science: pure numpy step functions of (state, inputs, params) -- wave transform (eq. 1), integral
feedback (eq. 4), plants and tasks, the delay channel, passivity, metrics (eqs. 6-7) and the vectorised
simulator. No clocks, sockets or files; imports only ``common.errors``/``common.units`` and ``common.wire``."""

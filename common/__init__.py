"""Shared layers, bottom-up: ``errors``/``units`` (foundation), ``wire`` (formats), ``science`` (pure
numpy models), ``proto`` (sans-I/O link and peer), ``io`` (adapters). A module imports only from its own
layer or those below; nothing in ``common`` imports ``master``, ``slave``, ``probe`` or ``app``."""

"""One module per training method (the registry, `ulee_core.registry`, says which implements what)."""

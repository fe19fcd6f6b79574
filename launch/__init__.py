"""Launch helpers (multi-host scripts)."""

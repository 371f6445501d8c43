"""Closed-loop simulation: NGSIM log replay (`replay`), its metrics (`metrics`) and the
optional highway-env adapter (`highway_env`, needs the `[sim]` extra)."""

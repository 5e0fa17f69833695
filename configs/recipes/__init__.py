"""Training recipes layered over a variant config (see base.yaml)."""

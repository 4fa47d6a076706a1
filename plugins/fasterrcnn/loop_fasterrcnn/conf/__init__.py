"""Config folder (package data on Hydra's search path)."""

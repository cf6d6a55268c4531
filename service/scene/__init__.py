"""Contract data models, frames and scene features (pure data; no simulator)."""

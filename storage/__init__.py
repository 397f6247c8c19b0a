"""Dataset root: scene shards, immutable versions, verification, readers (the pipeline -> model contract)."""

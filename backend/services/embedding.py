"""The process-wide phrase embedder (the model loads once per process, not per request)."""

from __future__ import annotations

from functools import lru_cache

from backend.learning.embedding import PhraseEmbedder


@lru_cache(maxsize=4)
def shared_embedder(model: str) -> PhraseEmbedder:
    return PhraseEmbedder(model=model)

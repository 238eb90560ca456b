"""Scripted experts that make demonstrations, one module per suite."""

from chunkrl.experts.metaworld import MetaWorldExpert, make_expert

__all__ = ["MetaWorldExpert", "make_expert"]

"""Scripted experts that make demonstrations, one module per suite, and `ScriptedPolicy`,
which runs them through the same evaluation as learned policies."""

from chunkrl.experts.metaworld import MetaWorldExpert, make_expert
from chunkrl.experts.scripted import ScriptedPolicy

__all__ = ["MetaWorldExpert", "ScriptedPolicy", "make_expert"]

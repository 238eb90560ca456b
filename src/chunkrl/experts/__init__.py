"""Scripted experts that make demonstrations, one module per suite, and `ScriptedPolicy`,
which runs them through the same evaluation as learned policies."""

from chunkrl.experts.metaworld import MetaWorldExpert
from chunkrl.experts.registry import make_expert, register_expert
from chunkrl.experts.scripted import ScriptedPolicy

__all__ = ["MetaWorldExpert", "ScriptedPolicy", "make_expert", "register_expert"]

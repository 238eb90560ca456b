"""Scripted experts that make demonstrations, one module per suite, and `ScriptedPolicy`,
which runs them through the same evaluation as learned policies."""

from chunkrl.experts import aloha as _aloha  # noqa: F401  (registers the ALOHA expert)
from chunkrl.experts import pusht as _pusht  # noqa: F401  (registers the Push-T expert)
from chunkrl.experts.aloha import AlohaExpert
from chunkrl.experts.metaworld import MetaWorldExpert
from chunkrl.experts.registry import make_expert, register_expert
from chunkrl.experts.scripted import ScriptedPolicy

__all__ = ["AlohaExpert", "MetaWorldExpert", "ScriptedPolicy", "make_expert", "register_expert"]

"""Agent specs (`expert`, `teacher:PATH.pt`, `distill:RUN`, ...) -> picklable Policy factories, for the CLI and the
study pipeline alike (the CLI only wires)."""
from __future__ import annotations

import functools
from pathlib import Path

from schemas.errors import DrivekitError, NotFoundError

AGENT_HELP = ("expert | constant | teacher:RUN_DIR_OR_PATH.pt | distill:RUN_DIR_OR_CKPT "
              "(a bare .pt path means teacher:PATH)")


def _kind_and_arg(spec: str) -> tuple[str, str]:
    """`KIND:ARG` split; a bare .pt path is `teacher:PATH`."""
    kind, _, arg = spec.partition(":")
    if not arg and spec.endswith(".pt"):
        return "teacher", spec
    return kind, arg


def agent_factory(spec: str):
    """Returns (factory, display name)."""
    kind, arg = _kind_and_arg(spec)
    if spec == "expert":
        # deferred: a spec imports only the policy it names (the expert and the constant agent need no torch)
        from datatools.sim.expert import RuleBasedExpert
        return functools.partial(RuleBasedExpert), "expert"
    if spec == "constant":
        # deferred: a spec imports only the policy it names (the expert and the constant agent need no torch)
        from datatools.collect.baselines import ConstantPolicy
        return functools.partial(ConstantPolicy, 0.3, 0.0), "constant"
    if kind == "teacher":
        # deferred: a spec imports only the policy it names (the expert and the constant agent need no torch)
        from distill.teacher.checkpoint import teacher_path
        from distill.teacher.policy import TeacherPolicy
        if not teacher_path(arg).is_file():
            raise NotFoundError(f"teacher checkpoint {arg} not found")
        return functools.partial(TeacherPolicy, arg), "teacher"
    if kind == "distill":
        if not Path(arg).exists():
            raise NotFoundError(f"distill checkpoint {arg} not found")
        # deferred: a spec imports only the policy it names (the expert and the constant agent need no torch)
        from distill.agent import DistillAgent
        return functools.partial(DistillAgent, arg), f"distill:{Path(arg).name}"
    raise DrivekitError(f"unknown agent {spec!r}; use {AGENT_HELP}")


def agent_spec_sha256(spec: str) -> str | None:
    """sha256 of the checkpoint agent `spec` drives with, without loading it (what its policy's `sha256` is); None
    for the expert and the constant agent."""
    kind, arg = _kind_and_arg(spec)
    if kind == "teacher":
        # deferred: a spec imports only what it names
        from distill.teacher.checkpoint import checkpoint_sha256, teacher_path
        return checkpoint_sha256(teacher_path(arg))
    if kind == "distill":
        # deferred: a spec imports only what it names
        from distill.checkpoint import agent_sha256
        return agent_sha256(arg)
    return None

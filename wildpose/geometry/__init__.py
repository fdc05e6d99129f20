"""Lie groups (SO3, SE3, Sim3) and pinhole projective geometry on plain tensors."""

from .lie import *  # noqa: F401,F403
from .lie import __all__ as _lie_all
from .projective import *  # noqa: F401,F403
from .projective import __all__ as _proj_all

__all__ = list(_lie_all) + list(_proj_all)

"""torch.compile for the sampler's hot functions, with a fallback to eager execution.

The sampler's time goes to the network's small matrix products and attention and to the
guidance's chains of elementwise ops on (5, B, 256) planes; eager PyTorch runs each op as
its own kernel over memory. Inductor fuses them into C++ loops: on the 2-core VM a 4 x 4
plan takes 0.40-0.43 s instead of 0.71-0.72 s (`DiffusionPlannerConfig.compile`).
Compiling costs once per process: about 60 s on the first plan on a machine, about 20 s
once inductor's on-disk cache holds the kernels (a later process; `TORCHINDUCTOR_CACHE_DIR`).

Inductor needs a C++ compiler at run time. Where compiling fails (none installed, an
unsupported platform), `Compiled` logs one warning and runs the function eagerly from then
on: slower, never wrong.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from typing import Any

import torch

log = logging.getLogger(__name__)


class Compiled:
    """`fn` through `torch.compile(dynamic=True)` (one kernel set for every batch size),
    or `fn` itself once compiling it has failed; `backend` as torch.compile's."""

    def __init__(self, fn: Callable[..., Any], backend: str | Callable = "inductor") -> None:
        self.fn = fn
        self._compiled: Callable[..., Any] | None = torch.compile(fn, dynamic=True,
                                                                  backend=backend)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self._compiled is not None:
            try:
                return self._compiled(*args, **kwargs)
            except torch._dynamo.exc.TorchDynamoException as exc:
                log.warning("torch.compile of %s failed, running it eagerly: %s",
                            getattr(self.fn, "__qualname__", self.fn),
                            str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
                self._compiled = None
        return self.fn(*args, **kwargs)

    @property
    def failed(self) -> bool:
        """True once compiling failed and `fn` runs eagerly."""
        return self._compiled is None


@functools.cache
def compiled(fn: Callable[..., Any]) -> Compiled:
    """The one `Compiled` of `fn` in this process (its kernels shared by every caller)."""
    return Compiled(fn)

"""Frozen TorchScript graphs of small modules, for sampling (the denoiser, SRDP's stage embedding).

A 16-step DDIM chunk calls the denoiser 16 times on a batch of one (or of a few envs). On a CPU most
of an eager call is Python and dispatcher overhead between ~60 small kernels, not arithmetic.
:class:`FrozenModule` traces a module once per input signature (shapes, dtypes, device) with
``torch.jit.trace`` and freezes it (``torch.jit.freeze``: parameters become constants, the graph is
inlined), which removes that overhead. The frozen graph runs the same aten kernels in the same
order on the same weights, so its output equals the eager module's bit for bit
(``tests/test_diffusion_frozen.py`` checks it on every method's network).

A graph holds a copy of the weights it was traced with. :meth:`FrozenModule.runner` compares each
parameter's in-place version counter (an optimizer step or ``load_state_dict`` bumps it) and storage
(``.to()`` moves it) with those the graphs were built from and rebuilds them when anything changed,
so a model that is still training never samples with stale weights.

Backends: ``frozen`` (the default) and ``eager``. ``SRDP_BENCH_SAMPLING=eager`` in the environment
selects eager everywhere; where tracing fails (a module the tracer cannot follow) the module warns
once and runs eagerly.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from typing import Callable, Iterator

import torch
from torch import nn

SAMPLING_BACKENDS = ("frozen", "eager")
SAMPLING_ENV_VAR = "SRDP_BENCH_SAMPLING"


_backend_override: list[str] = []


def default_sampling_backend() -> str:
    """The innermost :func:`sampling_backend` context's backend, else the one ``SRDP_BENCH_SAMPLING``
    names, else ``frozen``; an unknown name raises."""
    if _backend_override:
        return _backend_override[-1]
    name = os.environ.get(SAMPLING_ENV_VAR, "").strip() or "frozen"
    if name not in SAMPLING_BACKENDS:
        raise ValueError(f"{SAMPLING_ENV_VAR}={name!r} is not a sampling backend; valid: {', '.join(SAMPLING_BACKENDS)}")
    return name


@contextlib.contextmanager
def sampling_backend(name: str) -> Iterator[None]:
    """Sample with backend ``name`` inside the block (e.g. to time eager against frozen)."""
    if name not in SAMPLING_BACKENDS:
        raise ValueError(f"unknown sampling backend {name!r}; valid: {', '.join(SAMPLING_BACKENDS)}")
    _backend_override.append(name)
    try:
        yield
    finally:
        _backend_override.pop()


def _signature(*tensors: torch.Tensor | None) -> tuple:
    return tuple(None if t is None else (tuple(t.shape), t.dtype, t.device) for t in tensors)


class FrozenModule:
    """Frozen graphs of one module ``net(*tensors)``, built on first use per input signature.

    Positional arguments are tensors, trailing ones may be ``None`` (left out of the trace). Not an
    ``nn.Module`` (it must not appear in the owner's ``state_dict``); the owner keeps one and asks it
    for a :meth:`runner` (once per sampling run) or calls it.
    """

    def __init__(self, net: nn.Module):
        self.net = net
        self._graphs: dict[tuple, Callable] = {}
        self._tensors: list[torch.Tensor] | None = None
        self._weights_key: tuple | None = None
        self._failed: str | None = None

    def __getstate__(self) -> dict:
        """Copies (``copy.deepcopy`` of the owner, pickling) keep the module and rebuild their graphs."""
        return dict(net=self.net, _graphs={}, _tensors=None, _weights_key=None, _failed=None)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    def invalidate(self) -> None:
        """Drop the graphs; needed only after replacing a parameter or buffer *object* of the module
        (in-place changes, ``load_state_dict`` and ``.to()`` are detected)."""
        self._graphs.clear()
        self._tensors = self._weights_key = None

    def _current_weights_key(self) -> tuple:
        if self._tensors is None:   # walking the module tree costs ~1 ms; the tensors stay the same objects
            self._tensors = [*self.net.parameters(), *self.net.buffers()]
        return tuple((t._version, t.data_ptr()) for t in self._tensors)

    def runner(self, *args: torch.Tensor | None) -> Callable[..., torch.Tensor]:
        """A function with the module's signature for inputs shaped like ``args``: the frozen graph, or
        the eager module where freezing is unavailable (training mode, grad enabled, a failed trace,
        or the eager backend)."""
        if (self._failed is not None or self.net.training or torch.is_grad_enabled()
                or default_sampling_backend() == "eager"):
            return self.net
        key = self._current_weights_key()
        if key != self._weights_key:
            self._graphs.clear()
            self._weights_key = key
        sig = _signature(*args)
        graph = self._graphs.get(sig)
        if graph is None:
            graph = self._graphs[sig] = self._freeze(args)
        return graph

    def __call__(self, *args: torch.Tensor | None) -> torch.Tensor:
        return self.runner(*args)(*args)

    def _freeze(self, args: tuple) -> Callable[..., torch.Tensor]:
        n = len(args)
        while n and args[n - 1] is None:
            n -= 1
        args = args[:n]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")     # TracerWarnings on the shape checks, which hold per signature
                traced = torch.jit.trace(self.net, args, check_trace=False)
                frozen = torch.jit.freeze(traced.eval())
        except Exception as exc:   # the tracer cannot follow every module; eager is always right
            self._failed = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            warnings.warn(f"sampling with the eager denoiser: freezing it failed ({self._failed})", stacklevel=3)
            return self.net
        return lambda *a: frozen(*a[:n])

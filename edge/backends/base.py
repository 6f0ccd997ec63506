"""The one small interface every detector backend implements (Polygraphy's shape: a loader and a runner).

A *loader* is a callable object that holds the configuration (file, providers, threads, options)
and, when called, builds the backend's native object (an onnxruntime session, a TensorRT engine).
A *runner* wraps that object behind three things the detector needs: the graph's input and output
specs (name, shape, dtype) and ``run(x) -> y`` for a single-input, single-output detection graph.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TensorSpec:
    """A graph input or output as the backend reports it; symbolic dimensions are strings or None."""

    name: str
    shape: tuple[int | str | None, ...]
    dtype: np.dtype

    def describe(self) -> str:
        dims = "x".join(str(d) if d is not None else "?" for d in self.shape)
        return f"{self.name} {np.dtype(self.dtype).name}[{dims}]"


class Runner(abc.ABC):
    """A loaded graph that maps one input array to one output array."""

    #: human-readable backend description, e.g. ``onnxruntime 1.32 [CPUExecutionProvider]``
    name: str = "runner"

    @property
    @abc.abstractmethod
    def inputs(self) -> list[TensorSpec]: ...

    @property
    @abc.abstractmethod
    def outputs(self) -> list[TensorSpec]: ...

    @property
    def providers(self) -> list[str]:
        """Execution providers (or devices) actually in use, most preferred first."""
        return []

    @abc.abstractmethod
    def run(self, x: np.ndarray) -> np.ndarray:
        """Run the graph on ``x`` (shape and dtype of ``inputs[0]``) and return ``outputs[0]``."""

    def close(self) -> None:
        """Release the native object; the runner is unusable afterwards."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class Loader(abc.ABC):
    """Holds a backend's configuration; ``loader()`` builds the runner."""

    @abc.abstractmethod
    def __call__(self) -> Runner: ...

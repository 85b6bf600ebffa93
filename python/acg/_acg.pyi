"""Type stubs of the native module acg._acg (src/bindings/python.rs)."""

from os import PathLike
from typing import Any, Dict, List, Literal, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str
GUIDANCE_KINDS: List[str]

Guidance = Literal[
    "vanilla",
    "acg",
    "incoherent",
    "acg-sequential",
    "cfg",
    "wng",
    "ensemble",
    "smooth-action",
    "smooth-feature",
]
Device = Literal["cpu", "gpu", "auto"]
Precision = Literal["f32", "f16", "bf16"]
ArrayLike = npt.ArrayLike

class Policy:
    """A loaded action-head policy (see the module docs)."""

    def __init__(
        self,
        model_dir: Union[str, PathLike[str]],
        device: Device = "cpu",
        precision: Precision = "f32",
    ) -> None: ...
    def sample(
        self,
        vl_embeds: ArrayLike,
        state: ArrayLike,
        embodiment_id: ArrayLike,
        *,
        noise: Optional[ArrayLike] = None,
        seed: Optional[int] = None,
        steps: Optional[int] = None,
        guidance: Guidance = "acg",
        scale: Optional[float] = None,
        blocks: Optional[Sequence[int]] = None,
        sigma: Optional[float] = None,
        n: Optional[int] = None,
        vl_embeds_uncond: Optional[ArrayLike] = None,
        vl_attention_mask: Optional[ArrayLike] = None,
        image_mask: Optional[ArrayLike] = None,
        vl_attention_mask_uncond: Optional[ArrayLike] = None,
        image_mask_uncond: Optional[ArrayLike] = None,
        prior: Optional[ArrayLike] = None,
        prior_offset: Optional[int] = None,
        prior_beta: Optional[float] = None,
    ) -> npt.NDArray[np.float32]:
        """One action chunk per observation, float32 [B, T, A]."""
        ...
    def sample_prefix(
        self,
        prefix_keys: ArrayLike,
        prefix_values: ArrayLike,
        prefix_mask: ArrayLike,
        state: Optional[ArrayLike] = None,
        *,
        noise: Optional[ArrayLike] = None,
        seed: Optional[int] = None,
        steps: Optional[int] = None,
        guidance: Guidance = "acg",
        scale: Optional[float] = None,
        blocks: Optional[Sequence[int]] = None,
        sigma: Optional[float] = None,
        n: Optional[int] = None,
        prefix_keys_uncond: Optional[ArrayLike] = None,
        prefix_values_uncond: Optional[ArrayLike] = None,
        prefix_mask_uncond: Optional[ArrayLike] = None,
        prior: Optional[ArrayLike] = None,
        prior_offset: Optional[int] = None,
        prior_beta: Optional[float] = None,
    ) -> npt.NDArray[np.float32]:
        """SmolVLA / π0 / π0.5: one action chunk per observation from the VLM prefix's per-layer
        K/V cache ([L, B, P, G, d] keys and values, [B, P] mask; π0's state [B, state_dim]),
        float32 [B, T, A]."""
        ...
    @property
    def config(self) -> Dict[str, Any]: ...
    @property
    def device(self) -> str: ...
    @property
    def _debug_last_call(self) -> Optional[Dict[str, Optional[int]]]: ...

def jerk_rms(actions: ArrayLike, dt: float = 1.0) -> Union[float, npt.NDArray[np.float64]]:
    """RMS jerk per chunk: a float for [T, A], a float64 array [B] for [B, T, A]."""
    ...

def atv(actions: ArrayLike, dt: float = 1.0) -> Union[float, npt.NDArray[np.float64]]:
    """Action total variation per chunk: a float for [T, A], a float64 array [B] for [B, T, A]."""
    ...

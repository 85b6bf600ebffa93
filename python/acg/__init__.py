"""acg: the flow-matching action heads of robot VLA policies (GR00T) with Action Coherence
Guidance, from Python.

    import acg
    policy = acg.Policy("checkpoints/my-gr00t", device="cpu")
    actions = policy.sample(vl_embeds, state, embodiment_id, seed=0)   # float32 [B, T, A]
    acg.jerk_rms(actions)                                               # one value per chunk

Everything runs in the Rust engine (the ``acg._acg`` extension); this package only re-exports it.
See ``help(acg.Policy)`` and ``help(acg.Policy.sample)``.
"""

from ._acg import GUIDANCE_KINDS, Policy, __version__, atv, jerk_rms

__all__ = ["Policy", "jerk_rms", "atv", "GUIDANCE_KINDS", "__version__"]

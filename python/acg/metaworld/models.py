"""A committed Meta-World model: the acg checkpoint plus its task embedding (metaworld.json,
metaworld.safetensors; written by tools/train_metaworld.py), turned into the engine's inputs."""

from __future__ import annotations

import json
import os
from typing import Optional

import numpy as np

from . import envs


class MetaworldModel:
    def __init__(self, model_dir: str, device: str = "cpu", precision: str = "f32"):
        import acg
        from safetensors.numpy import load_file

        meta_path = os.path.join(model_dir, "metaworld.json")
        if not os.path.isfile(meta_path):
            raise ValueError(f"{model_dir}: not a Meta-World model (no metaworld.json; see docs/metaworld.md)")
        with open(meta_path) as f:
            self.meta = json.load(f)
        side_path = os.path.join(model_dir, "metaworld.safetensors")
        if not os.path.isfile(side_path):
            raise ValueError(f"{model_dir}: metaworld.safetensors (the task embedding) is missing")
        self.side = {k: v.astype(np.float32) for k, v in load_file(side_path).items()}
        self.family = self.meta.get("family")
        if self.family not in ("gr00t", "smolvla"):
            raise ValueError(f"{meta_path}: family {self.family!r} is neither gr00t nor smolvla")
        self.dir = model_dir
        self.policy = acg.Policy(model_dir, device=device, precision=precision)
        c = self.policy.config
        self.horizon = int(c["horizon"])
        self.action_dim = int(c["action_dim"])
        if self.action_dim != envs.ACTION_DIM:
            raise ValueError(f"{model_dir}: the model's action_dim is {self.action_dim}, Meta-World's action is "
                             f"{envs.ACTION_DIM}-d")
        state_dim = int(self.meta.get("state_dim", -1))
        if state_dim != envs.STATE_DIM or self.side["state_mean"].shape != (envs.STATE_DIM,):
            raise ValueError(f"{model_dir}: the model's state is {state_dim}-d (state_mean "
                             f"{self.side['state_mean'].shape}), Meta-World's observation is {envs.STATE_DIM}-d")
        if self.family == "gr00t" and int(c.get("max_state_dim", 0)) < envs.STATE_DIM:
            raise ValueError(f"{model_dir}: max_state_dim {c.get('max_state_dim')} < Meta-World's "
                             f"{envs.STATE_DIM}-d state")
        self.tasks = list(self.meta["tasks"])
        self.null_row = int(self.meta["null_task_row"])
        if self.side["task_tokens"].shape[0] != len(self.tasks) + 1:
            raise ValueError(f"{side_path}: task_tokens has {self.side['task_tokens'].shape[0]} rows for "
                             f"{len(self.tasks)} tasks + 1")
        self.default_blocks = list(self.meta.get("acg_blocks") or c["acg_defaults"]["blocks"])
        self.self_attention_blocks = list(c["self_attention_blocks"])

    def task_row(self, task: str) -> int:
        if task not in self.tasks:
            raise ValueError(f"task {task!r} is not one the model {self.dir} was trained on ({', '.join(self.tasks)})")
        return self.tasks.index(task)

    def norm_state(self, obs: np.ndarray) -> np.ndarray:
        return ((np.asarray(obs, np.float32) - self.side["state_mean"]) / self.side["state_std"]).astype(np.float32)

    def _prefix(self, st: np.ndarray, row: int):
        s = self.side
        tok = np.concatenate([s["task_tokens"][row], (s["state_proj_weight"] @ st + s["state_proj_bias"])[None]], 0)
        wk, wv = s["prefix_k_proj"], s["prefix_v_proj"]  # [L, G*d, F]
        L, W, _ = wk.shape
        P = tok.shape[0]
        kv_heads = int(self.meta["kv_heads"])
        k = np.einsum("lwf,pf->lpw", wk, tok).reshape(L, 1, P, kv_heads, W // kv_heads)
        v = np.einsum("lwf,pf->lpw", wv, tok).reshape(L, 1, P, kv_heads, W // kv_heads)
        return np.ascontiguousarray(k, np.float32), np.ascontiguousarray(v, np.float32), np.ones((1, P), np.bool_)

    def sample(self, obs: np.ndarray, task: str, guidance: str, seed: int, **kw) -> np.ndarray:
        """One chunk [T, 4] for one env observation (unclipped: the env clips)."""
        return self.sample_state(self.norm_state(obs), self.task_row(task), guidance, seed=seed, **kw)

    def sample_state(self, st: np.ndarray, row: int, guidance: str, seed: Optional[int] = None,
                     noise: Optional[np.ndarray] = None, prior: Optional[np.ndarray] = None,
                     prior_offset: Optional[int] = None, **kw) -> np.ndarray:
        """One chunk [T, 4] from a normalised state [39] and a task-embedding row (the null row is
        the unconditional input), with `seed` or an explicit `noise` [T, 4]."""
        extra = {k: v for k, v in kw.items() if v is not None}
        if noise is not None:
            extra["noise"] = np.ascontiguousarray(np.asarray(noise, np.float32)[None])
        else:
            extra["seed"] = seed
        if prior is not None:
            extra.update(prior=np.asarray(prior, np.float32)[None], prior_offset=prior_offset)
        if self.family == "gr00t":
            vl = self.side["task_tokens"][row][None]
            if guidance == "cfg":
                extra["vl_embeds_uncond"] = self.side["task_tokens"][self.null_row][None]
            a = self.policy.sample(vl, st[None], np.zeros(1, np.int64), guidance=guidance, **extra)
        else:
            k, v, m = self._prefix(st, row)
            if guidance == "cfg":
                ku, vu, mu = self._prefix(st, self.null_row)
                extra.update(prefix_keys_uncond=ku, prefix_values_uncond=vu, prefix_mask_uncond=mu)
            a = self.policy.sample_prefix(k, v, m, guidance=guidance, **extra)
        return a[0]

"""LeRobot 0.4.4's SmolVLA, π0 and π0.5 policies, loaded from LeRobot's own module files, plus a
guided sampler applied *around* the upstream modules (ACG, incoherent, CFG, ensemble).

Nothing here re-implements a model: the networks, the prefix pass (`embed_prefix` + the VLM
forward with the KV cache) and the denoising step (`denoise_step`) are LeRobot's code, run
unchanged. This file only

* makes LeRobot's internal imports local: the model files of `lerobot/policies/{smolvla,pi0,pi05}`
  (and the small real files they need: `configs/types.py`, `utils/constants.py`,
  `policies/rtc/configuration_rtc.py`) are loaded with importlib from an unpacked LeRobot wheel;
  the framework modules around them (`PreTrainedConfig`, `PreTrainedPolicy`, optimizer presets,
  RTC processor, hub helpers) are replaced by minimal stubs in `sys.modules` (`install_stubs`);
* builds the VLM configs locally instead of from the hub (`tiny_smolvlm_config`,
  `GEMMA_VARIANTS`), see tools/README.md;
* writes/reads LeRobot's saved-policy layout (`config.json` as draccus writes it, `model.safetensors`
  via `safetensors.torch.save_model` as `PreTrainedPolicy.save_pretrained` does);
* runs the Euler loop of `sample_actions` itself so that guidance can combine two upstream
  `denoise_step` evaluations per step (`sample`); `incoherent_attention` swaps the attention of the
  chosen expert layers for the identity map (action rows get their own V) by monkeypatching the
  attention function the upstream layer calls.

π0 / π0.5 need the patched transformers that LeRobot 0.4.4's `modeling_pi0.py` checks for
(`transformers.models.siglip.check`): transformers 4.53.2 with openpi's `transformers_replace`
files copied over it (tools/setup_openpi_env.sh). SmolVLA runs on stock transformers 4.57.
"""

from __future__ import annotations

import ast
import contextlib
import copy
import dataclasses
import enum
import importlib.util
import json
import math
import os
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence

import torch

HERE = Path(__file__).resolve().parent


def _default_lerobot_src() -> Path:
    """`LEROBOT_SRC`, else the folder holding an installed `lerobot` package (located, not
    imported: `import lerobot.policies` pulls the whole framework), else the unpacked wheel's
    conventional place."""
    if "LEROBOT_SRC" in os.environ:
        return Path(os.environ["LEROBOT_SRC"])
    import importlib.util

    spec = importlib.util.find_spec("lerobot")
    if spec is not None and spec.origin:
        return Path(spec.origin).resolve().parent.parent
    return Path("/work/upstream/lerobot-0.4.4")


DEFAULT_LEROBOT_SRC = _default_lerobot_src()
FAMILIES = ("smolvla", "pi0", "pi05")

_STATE: Dict[str, Any] = {"src": None, "mods": {}}


# --------------------------------------------------------------------------------------
# Loading LeRobot's module files with local stubs for the framework around them
# --------------------------------------------------------------------------------------


def _pkg(name: str) -> types.ModuleType:
    if name in sys.modules:
        return sys.modules[name]
    m = types.ModuleType(name)
    m.__path__ = []  # a namespace-like package: submodules are registered by hand
    sys.modules[name] = m
    parent, _, child = name.rpartition(".")
    if parent:
        setattr(_pkg(parent), child, m)
    return m


def _load_file(name: str, path: Path) -> types.ModuleType:
    if name in sys.modules and getattr(sys.modules[name], "__file__", None) == str(path):
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    parent, _, child = name.rpartition(".")
    if parent:
        setattr(_pkg(parent), child, mod)
    spec.loader.exec_module(mod)
    return mod


def _stub(name: str, **attrs) -> types.ModuleType:
    m = types.ModuleType(name)
    m.__dict__.update(attrs)
    sys.modules[name] = m
    parent, _, child = name.rpartition(".")
    if parent:
        setattr(_pkg(parent), child, m)
    return m


def _function_from_file(path: Path, fname: str, env: dict):
    """Exec one top-level function of an upstream file (its source, unchanged) in `env`."""
    tree = ast.parse(path.read_text())
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == fname:
            code = ast.get_source_segment(path.read_text(), node)
            exec(compile(code, f"{path}:{fname}", "exec"), env)
            return env[fname]
    raise RuntimeError(f"{fname} not found in {path}")


def install_stubs(src: Path = DEFAULT_LEROBOT_SRC) -> None:
    """Register `lerobot.*` in sys.modules: real small files + stubs for the framework."""
    if _STATE["src"] is not None:
        if Path(_STATE["src"]) != Path(src):
            raise RuntimeError(f"LeRobot already loaded from {_STATE['src']}, not {src}")
        return
    lr = Path(src) / "lerobot"
    if not (lr / "policies" / "smolvla" / "modeling_smolvla.py").is_file():
        raise FileNotFoundError(f"no unpacked LeRobot at {src} (expected {lr}/policies/smolvla/...)")
    _pkg("lerobot")
    types_mod = _load_file("lerobot.configs.types", lr / "configs" / "types.py")
    _load_file("lerobot.utils.constants", lr / "utils" / "constants.py")

    @dataclass
    class PreTrainedConfig:
        """Stub of lerobot.configs.policies.PreTrainedConfig: the same base fields, in the same
        order (so config.json has LeRobot's keys); `register_subclass` records the `type` name."""

        n_obs_steps: int = 1
        input_features: Optional[dict] = field(default_factory=dict)
        output_features: Optional[dict] = field(default_factory=dict)
        device: Optional[str] = None
        use_amp: bool = False
        use_peft: bool = False
        push_to_hub: bool = True
        repo_id: Optional[str] = None
        private: Optional[bool] = None
        tags: Optional[list] = None
        license: Optional[str] = None
        pretrained_path: Optional[Path] = None

        def __post_init__(self) -> None:
            if not self.device:
                self.device = "cpu"

        @classmethod
        def register_subclass(cls, name):
            def deco(sub):
                sub._choice_name = name
                return sub

            return deco

        @property
        def type(self) -> str:
            return self._choice_name

        @property
        def image_features(self) -> dict:
            if not self.input_features:
                return {}
            return {k: ft for k, ft in self.input_features.items()
                    if ft.type is types_mod.FeatureType.VISUAL}

        @property
        def robot_state_feature(self):
            for k, ft in (self.input_features or {}).items():
                if ft.type is types_mod.FeatureType.STATE and k == "observation.state":
                    return ft
            return None

        @property
        def action_feature(self):
            for k, ft in (self.output_features or {}).items():
                if ft.type is types_mod.FeatureType.ACTION and k == "action":
                    return ft
            return None

    _stub("lerobot.configs.policies", PreTrainedConfig=PreTrainedConfig)

    class _Preset:  # optimizer / scheduler presets: never used for inference
        def __init__(self, **kw):
            self.__dict__.update(kw)

    _stub("lerobot.optim.optimizers", AdamWConfig=_Preset, OptimizerConfig=_Preset)
    _stub("lerobot.optim.schedulers", CosineDecayWithWarmupSchedulerConfig=_Preset,
          LRSchedulerConfig=_Preset)
    _load_file("lerobot.policies.rtc.configuration_rtc", lr / "policies" / "rtc" / "configuration_rtc.py")

    class RTCProcessor:  # RTC is off (rtc_config None) in everything here
        def __init__(self, *a, **k):
            raise RuntimeError("RTC is not supported by these tools")

    _stub("lerobot.policies.rtc.modeling_rtc", RTCProcessor=RTCProcessor)

    class PreTrainedPolicy(torch.nn.Module):
        """Stub of lerobot.policies.pretrained.PreTrainedPolicy (config holder; saving is done by
        `save_policy` exactly as PreTrainedPolicy._save_pretrained: safetensors.torch.save_model)."""

        config_class = None
        name = None

        def __init__(self, config, *inputs, **kwargs):
            super().__init__()
            self.config = config

    _stub("lerobot.policies.pretrained", PreTrainedPolicy=PreTrainedPolicy, T=Any)

    def populate_queues(queues, batch, exclude_keys=None):
        raise RuntimeError("select_action queues are not used by these tools")

    _stub("lerobot.policies.utils", populate_queues=populate_queues)
    env = {"torch": torch}
    get_safe_dtype = _function_from_file(lr / "utils" / "utils.py", "get_safe_dtype", env)
    _stub("lerobot.utils.utils", get_safe_dtype=get_safe_dtype)
    _stub("lerobot.utils.import_utils", _transformers_available=True)
    _STATE["src"] = str(src)


def load_family(family: str, src: Path = DEFAULT_LEROBOT_SRC) -> types.SimpleNamespace:
    """Load the upstream config + modeling modules of one family (cached)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r} (expected one of {FAMILIES})")
    if family in _STATE["mods"]:
        return _STATE["mods"][family]
    install_stubs(src)
    pol = Path(src) / "lerobot" / "policies" / family
    if family == "smolvla":
        require_smolvla_transformers()
        cfg = _load_file("lerobot.policies.smolvla.configuration_smolvla", pol / "configuration_smolvla.py")
        vlm = _load_file("lerobot.policies.smolvla.smolvlm_with_expert", pol / "smolvlm_with_expert.py")
        mdl = _load_file("lerobot.policies.smolvla.modeling_smolvla", pol / "modeling_smolvla.py")
        ns = types.SimpleNamespace(family=family, config_mod=cfg, expert_mod=vlm, modeling=mdl,
                                   Config=cfg.SmolVLAConfig, Policy=mdl.SmolVLAPolicy)
    else:
        require_openpi_transformers()
        cfg = _load_file(f"lerobot.policies.{family}.configuration_{family}", pol / f"configuration_{family}.py")
        mdl = _load_file(f"lerobot.policies.{family}.modeling_{family}", pol / f"modeling_{family}.py")
        C = cfg.PI0Config if family == "pi0" else cfg.PI05Config
        P = mdl.PI0Policy if family == "pi0" else mdl.PI05Policy
        ns = types.SimpleNamespace(family=family, config_mod=cfg, modeling=mdl, Config=C, Policy=P)
        _patch_gemma_variants(mdl)
    ns.types = sys.modules["lerobot.configs.types"]
    _STATE["mods"][family] = ns
    return ns


def require_smolvla_transformers() -> None:
    """LeRobot 0.4.4 pins transformers >= 4.57.1 for SmolVLA; SmolVLM's prefix differs under the
    4.53.2 that π0 needs (measured: the fixture's prefix keys change by O(1))."""
    import transformers
    from packaging.version import Version
    if Version(transformers.__version__.split("+")[0]) < Version("4.57.1"):
        raise SystemExit(f"SmolVLA needs transformers >= 4.57.1 (LeRobot 0.4.4's pin), found "
                         f"{transformers.__version__}: use /work/pyenv-lerobot/bin/python")


def require_openpi_transformers() -> None:
    try:
        from transformers.models.siglip import check
        ok = check.check_whether_transformers_replace_is_installed_correctly()
    except ImportError:
        ok = False
    if not ok:
        import transformers
        raise SystemExit(
            "π0/π0.5 of LeRobot 0.4.4 need transformers 4.53.2 patched with openpi's "
            f"transformers_replace (found transformers {transformers.__version__} at "
            f"{os.path.dirname(transformers.__file__)} without it): run tools/setup_openpi_env.sh "
            "and use /work/pyenv-openpi/bin/python")


# --------------------------------------------------------------------------------------
# Local VLM configs (LeRobot builds them from the hub)
# --------------------------------------------------------------------------------------

# π0/π0.5: LeRobot's get_gemma_config knows gemma_300m and gemma_2b only. Test-size variants are
# added under other names; a checkpoint folder that uses them carries `gemma_variants.json`.
GEMMA_VARIANTS: Dict[str, dict] = {}
GEMMA_VARIANTS_FILE = "gemma_variants.json"
# Pinned sizes of the parts that PaliGemmaWithExpertModel hard-codes for the real model (vocab
# 257152, SigLIP-so400m vision tower): only the prefix side, which the engine never runs.
PI_TINY_VISION: Dict[str, Any] = {}
SMOLVLM_CONFIG_FILE = "vlm_config.json"


def _patch_gemma_variants(mdl) -> None:
    if getattr(mdl, "_acg_patched", False):
        return
    orig = mdl.get_gemma_config

    def get_gemma_config(variant: str):
        if variant in ("gemma_300m", "gemma_2b"):
            return orig(variant)
        if variant in GEMMA_VARIANTS:
            return mdl.GemmaConfig(**GEMMA_VARIANTS[variant])
        raise ValueError(f"Unknown variant: {variant} (not in {GEMMA_VARIANTS_FILE} either)")

    mdl.get_gemma_config = get_gemma_config
    real_pali = mdl.PaliGemmaForConditionalGeneration
    real_gemma = mdl.GemmaForCausalLM

    def pali(config):
        # PaliGemmaWithExpertModel sets vocab 257152 and SigLIP-so400m sizes right before this call;
        # a test-size policy overrides them here (prefix side only; expert untouched).
        if PI_TINY_VISION:
            v = PI_TINY_VISION
            config._vocab_size = v["vocab_size"]
            config.image_token_index = v["vocab_size"] - 1
            config.text_config.vocab_size = v["vocab_size"]
            for k in ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                      "patch_size"):
                setattr(config.vision_config, k, v["vision"][k])
            config.vision_config.projection_dim = config.text_config.hidden_size
        return real_pali(config=config)

    def gemma(config):
        if PI_TINY_VISION:
            config.vocab_size = PI_TINY_VISION["vocab_size"]
        return real_gemma(config=config)

    mdl.PaliGemmaForConditionalGeneration = pali
    mdl.GemmaForCausalLM = gemma
    mdl._acg_patched = True


def smolvlm_config_from_dict(d: dict):
    from transformers import SmolVLMConfig
    d = dict(d)
    for k in ("model_type", "transformers_version", "architectures"):
        d.pop(k, None)
    return SmolVLMConfig(**d)


@contextlib.contextmanager
def local_smolvlm(ns, vlm_config, image_token_ids=(None, None)):
    """SmolVLMWithExpertModel calls AutoConfig/AutoProcessor.from_pretrained(vlm_model_name);
    answer both locally (the processor is only asked for two special-token ids)."""
    mod = ns.expert_mod
    saved = (mod.AutoConfig, mod.AutoProcessor)
    vocab = vlm_config.text_config.vocab_size
    fake, glob = image_token_ids
    tok = types.SimpleNamespace(fake_image_token_id=fake if fake is not None else vocab - 3,
                                global_image_token_id=glob if glob is not None else vocab - 2)
    mod.AutoConfig = types.SimpleNamespace(from_pretrained=lambda *a, **k: copy.deepcopy(vlm_config))
    mod.AutoProcessor = types.SimpleNamespace(from_pretrained=lambda *a, **k: types.SimpleNamespace(tokenizer=tok))
    try:
        yield
    finally:
        mod.AutoConfig, mod.AutoProcessor = saved


# --------------------------------------------------------------------------------------
# config.json (as LeRobot / draccus writes it) and the saved-policy folder
# --------------------------------------------------------------------------------------


def _encode(v):
    if isinstance(v, enum.Enum):
        return v.value
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _encode(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, dict):
        return {str(k): _encode(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_encode(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    return v


def config_to_json(cfg) -> dict:
    """draccus.dump's JSON of a policy config: `type` first, then every dataclass field in order
    (enums by value, tuples as lists, PolicyFeature as {type, shape})."""
    out = {"type": cfg.type}
    for f in dataclasses.fields(cfg):
        out[f.name] = _encode(getattr(cfg, f.name))
    return out


def config_from_json(ns, d: dict):
    """Parse config.json back into the upstream config dataclass (what draccus.parse does)."""
    d = dict(d)
    t = d.pop("type", None)
    if t != ns.family:
        raise ValueError(f"config.json has type {t!r}, expected {ns.family!r}")
    T = ns.types
    kw = {}
    names = {f.name: f for f in dataclasses.fields(ns.Config)}
    for k, v in d.items():
        if k not in names:
            raise ValueError(f"config.json: unknown key {k!r} for {ns.family}")
        if k in ("input_features", "output_features") and v is not None:
            v = {n: T.PolicyFeature(type=T.FeatureType(ft["type"]), shape=tuple(ft["shape"])) for n, ft in v.items()}
        elif k == "normalization_mapping":
            v = {n: T.NormalizationMode(m) for n, m in v.items()}
        elif isinstance(v, list) and k not in ("tags",):
            v = tuple(v)
        kw[k] = v
    real_variants = {}
    if ns.family != "smolvla":
        # LeRobot's __post_init__ only accepts its two variant names; test-size names are set after.
        for k in ("paligemma_variant", "action_expert_variant"):
            if kw.get(k) not in (None, "gemma_300m", "gemma_2b"):
                real_variants[k] = kw[k]
                kw[k] = "gemma_300m"
    cfg = ns.Config(**kw)
    for k, v in real_variants.items():
        setattr(cfg, k, v)
    return cfg


def save_policy(policy, folder: Path, extra_json: Optional[Dict[str, dict]] = None) -> None:
    """LeRobot's saved-policy layout: config.json (indent 4, as draccus) + model.safetensors written
    with safetensors.torch.save_model (what PreTrainedPolicy._save_pretrained calls)."""
    from safetensors.torch import save_model
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for f in folder.iterdir():
        f.unlink()
    with open(folder / "config.json", "w") as f:
        json.dump(config_to_json(policy.config), f, indent=4)
    for name, obj in (extra_json or {}).items():
        with open(folder / name, "w") as f:
            json.dump(obj, f, indent=2)
            f.write("\n")
    # No metadata argument, as LeRobot (save_model then records only the dropped tied names).
    save_model(policy, str(folder / "model.safetensors"))


def build_policy(ns, cfg, vlm_config=None, variants: Optional[dict] = None, tiny_vision=None):
    """Instantiate the upstream policy class for `cfg` with local VLM configs (random init)."""
    if ns.family == "smolvla":
        with local_smolvlm(ns, vlm_config):
            return ns.Policy(cfg)
    GEMMA_VARIANTS.clear()
    GEMMA_VARIANTS.update(variants or {})
    PI_TINY_VISION.clear()
    PI_TINY_VISION.update(tiny_vision or {})
    return ns.Policy(cfg)


def load_policy(folder: Path, compute_dtype=torch.float32):
    """Load a saved-policy folder written by `save_policy` (config.json, model.safetensors and the
    local VLM description); every tensor is upcast to `compute_dtype`. Returns (ns, policy)."""
    from safetensors.torch import load_file
    folder = Path(folder)
    d = json.loads((folder / "config.json").read_text())
    ns = load_family(d.get("type"))
    extra = {}
    if ns.family == "smolvla":
        vc = smolvlm_config_from_dict(json.loads((folder / SMOLVLM_CONFIG_FILE).read_text()))
        extra["vlm_config"] = vc
    else:
        vf = folder / GEMMA_VARIANTS_FILE
        meta = json.loads(vf.read_text()) if vf.is_file() else {}
        extra["variants"] = meta.get("variants", {})
        extra["tiny_vision"] = meta.get("prefix_side", {})
        d["dtype"] = "float32" if compute_dtype == torch.float32 else d.get("dtype", "float32")
    cfg = config_from_json(ns, d)
    policy = build_policy(ns, cfg, **extra)
    sd = load_file(str(folder / "model.safetensors"))
    sd = {k: v.to(compute_dtype) if v.is_floating_point() else v for k, v in sd.items()}
    missing, unexpected = policy.load_state_dict(sd, strict=False)
    # save_model drops all but one name of tied parameters (PaliGemma's lm_head = embed_tokens,
    # the expert's lm_head): a missing name is fine when a name tied to it was loaded.
    groups: Dict[int, set] = {}
    for k, t in policy.state_dict(keep_vars=True).items():
        groups.setdefault(id(t), set()).add(k)
    tied = {k for g in groups.values() for k in g if k in missing and g - set(missing)}
    if set(missing) - tied or unexpected:
        raise RuntimeError(f"{folder}: missing {sorted(set(missing) - tied)}, unexpected {sorted(unexpected)}")
    policy.to(compute_dtype).eval()
    return ns, policy


# --------------------------------------------------------------------------------------
# The expert: per-family access to the upstream denoise_step, prefix K/V from OBS tensors
# --------------------------------------------------------------------------------------


def expert_layers(policy, family: str):
    if family == "smolvla":
        return policy.model.vlm_with_expert.lm_expert.layers
    return policy.model.paligemma_with_expert.gemma_expert.model.layers


def self_attention_layers(policy, family: str) -> List[int]:
    """Expert layers whose attention includes the action tokens themselves (ACG-perturbable)."""
    n = len(expert_layers(policy, family))
    if family != "smolvla":
        return list(range(n))
    vwe = policy.model.vlm_with_expert
    if "cross" not in vwe.attention_mode:
        return list(range(vwe.num_vlm_layers))
    k = vwe.self_attn_every_n_layers
    return [i for i in range(vwe.num_vlm_layers) if k > 0 and i % k == 0]


def default_acg_layers(policy, family: str) -> List[int]:
    """Proposed default ACG layers (docs/models/vla-experts.md): SmolVLA, the self-attention layers
    l with ceil(3L/8) <= l < ceil(3L/4) (GR00T-N1's 4th-6th of 8 self-attention blocks: 6, 8, 10
    of 16); π0/π0.5, the layers l with ceil(4L/9) <= l < ceil(11L/18) (8, 9, 10 of 18)."""
    sa = self_attention_layers(policy, family)
    if family == "smolvla":
        L = policy.model.vlm_with_expert.num_vlm_layers
        lo, hi = math.ceil(3 * L / 8), math.ceil(3 * L / 4)
    else:
        L = len(expert_layers(policy, family))
        lo, hi = math.ceil(4 * L / 9), math.ceil(11 * L / 18)
    return [l for l in sa if lo <= l < hi]


def kv_dtype(policy, family: str) -> torch.dtype:
    """The dtype the expert's attention runs in (the cached K/V are concatenated with its own)."""
    return expert_layers(policy, family)[0].self_attn.q_proj.weight.dtype


def kv_from_obs(family: str, keys: torch.Tensor, values: torch.Tensor, dtype=torch.float32):
    """OBS prefix_keys/values [L, B, P, kv_heads, head_dim] -> the upstream past_key_values."""
    if family == "smolvla":
        return {l: {"key_states": keys[l].to(dtype), "value_states": values[l].to(dtype)} for l in range(keys.shape[0])}
    from transformers.cache_utils import DynamicCache
    cache = DynamicCache()
    for l in range(keys.shape[0]):
        cache.update(keys[l].transpose(1, 2).to(dtype).contiguous(), values[l].transpose(1, 2).to(dtype).contiguous(), l)
    return cache


class Obs:
    """One chunk's conditioning in the engine's OBS form (f32 tensors)."""

    def __init__(self, prefix_keys, prefix_values, prefix_mask, state=None):
        self.keys, self.values = prefix_keys, prefix_values
        self.mask = prefix_mask.bool()
        self.state = state

    @property
    def batch(self) -> int:
        return self.mask.shape[0]

    def repeat(self, n: int) -> "Obs":
        """Batch row r = item r % B (the engine's rule for ensemble draws)."""
        st = None if self.state is None else self.state.repeat(n, 1)
        return Obs(self.keys.repeat(1, n, 1, 1, 1), self.values.repeat(1, n, 1, 1, 1), self.mask.repeat(n, 1), st)

    def item(self, b: int) -> "Obs":
        st = None if self.state is None else self.state[b:b + 1]
        return Obs(self.keys[:, b:b + 1], self.values[:, b:b + 1], self.mask[b:b + 1], st)


def pad_state(policy, state):
    if state is None:
        return None
    m = policy.config.max_state_dim
    if state.shape[-1] > m:
        raise ValueError(f"state dim {state.shape[-1]} > max_state_dim {m}")
    return torch.nn.functional.pad(state, (0, m - state.shape[-1]))


@torch.no_grad()
def velocity(policy, family: str, obs: Obs, x: torch.Tensor, time_tensor: torch.Tensor, kv=None):
    """One upstream denoise_step on OBS-form conditioning."""
    model = policy.model
    dtype = kv_dtype(policy, family)
    if kv is None:
        kv = kv_from_obs(family, obs.keys, obs.values, dtype)
    if family == "smolvla":
        return model.denoise_step(prefix_pad_masks=obs.mask, past_key_values=kv, x_t=x, timestep=time_tensor)
    if family == "pi0":
        return model.denoise_step(state=pad_state(policy, obs.state), prefix_pad_masks=obs.mask,
                                  past_key_values=kv, x_t=x, timestep=time_tensor)
    return model.denoise_step(prefix_pad_masks=obs.mask, past_key_values=kv, x_t=x, timestep=time_tensor)


# --------------------------------------------------------------------------------------
# ACG's incoherent pass: identity attention for the action rows, around the upstream modules
# --------------------------------------------------------------------------------------


def _identity_rows(value_bkhd: torch.Tensor, n_q: int, heads: int) -> torch.Tensor:
    """Own V of the last n_q key rows, per query head (head h reads kv head h // (heads/kv_heads)):
    value [B, K, kvh, hd] -> [B, n_q, heads, hd]."""
    B, K, kvh, hd = value_bkhd.shape
    own = value_bkhd[:, K - n_q:]
    return own[:, :, :, None, :].expand(B, n_q, kvh, heads // kvh, hd).reshape(B, n_q, heads, hd)


@contextlib.contextmanager
def incoherent_attention(policy, family: str, layers: Sequence[int]):
    """Within the block, the chosen expert layers use the identity attention map for the action
    tokens: each action row's attention output is its own value vector (its kv head under GQA/MQA),
    then o_proj as usual. Prefix rows (never computed by the expert) and π0's state row keep the
    normal attention. Implemented by swapping the attention function the upstream layer calls."""
    layers = sorted(set(int(l) for l in layers))
    allowed = self_attention_layers(policy, family)
    bad = [l for l in layers if l not in allowed]
    if bad:
        raise ValueError(f"{family}: layers {bad} are not self-attention layers over the action tokens "
                         f"(allowed: {allowed})")
    if not layers:
        yield
        return
    if family == "smolvla":
        vwe = policy.model.vlm_with_expert
        orig_layer = vwe.forward_attn_layer
        orig_iface = vwe.get_attention_interface
        flag = {"on": False}

        def identity_attention(attention_mask, batch_size, head_dim, query_states, key_states, value_states):
            # query [B, T, H, hd] (the action tokens), value [B, P+T, kvh, hd]
            n_q, heads = query_states.shape[1], vwe.num_attention_heads
            out = _identity_rows(value_states, n_q, heads)
            return out.reshape(batch_size, n_q, heads * head_dim)

        def forward_attn_layer(model_layers, inputs_embeds, layer_idx, *a, **k):
            flag["on"] = layer_idx in layers and not k.get("fill_kv_cache", True)
            try:
                return orig_layer(model_layers, inputs_embeds, layer_idx, *a, **k)
            finally:
                flag["on"] = False

        vwe.forward_attn_layer = forward_attn_layer
        vwe.get_attention_interface = lambda: identity_attention if flag["on"] else orig_iface()
        try:
            yield
        finally:
            del vwe.forward_attn_layer
            del vwe.get_attention_interface
        return
    from transformers.models.gemma import modeling_gemma
    orig = modeling_gemma.eager_attention_forward
    targets = {id(expert_layers(policy, family)[l].self_attn) for l in layers}
    row0 = 1 if family == "pi0" else 0  # π0's suffix row 0 is the state token: unchanged

    def eager_attention_forward(module, query, key, value, attention_mask, scaling, dropout=0.0, **kw):
        out, w = orig(module, query, key, value, attention_mask, scaling, dropout=dropout, **kw)
        if id(module) not in targets:
            return out, w
        # query [B, H, S, hd], value [B, kvh, P+S, hd], out [B, S, H, hd]
        S, H = query.shape[2], query.shape[1]
        own = _identity_rows(value.transpose(1, 2), S, H).to(out.dtype)
        out = out.clone()
        out[:, row0:] = own[:, row0:]
        return out, w

    modeling_gemma.eager_attention_forward = eager_attention_forward
    try:
        yield
    finally:
        modeling_gemma.eager_attention_forward = orig


# --------------------------------------------------------------------------------------
# Guided sampler: sample_actions' Euler loop with two upstream evaluations per step
# --------------------------------------------------------------------------------------

GUIDANCES = ("vanilla", "acg", "incoherent", "cfg", "ensemble")


@torch.no_grad()
def sample(policy, family: str, obs: Obs, noise: torch.Tensor, steps: int, guidance: str = "vanilla",
           scale: float = 1.0, layers: Sequence[int] = (), obs_uncond: Optional[Obs] = None,
           n: int = 1) -> torch.Tensor:
    """The loop of LeRobot's sample_actions (t = 1 + i·dt, dt = -1/N, x += dt·v) with
    v = s·v − (s−1)·v_IC (acg), v_IC (incoherent), v_u + s·(v_c − v_u) (cfg), or, for ensemble,
    n draws (noise [n·B, T, A], row r uses obs item r % B) averaged."""
    if guidance not in GUIDANCES:
        raise ValueError(f"unknown guidance {guidance!r}")
    if guidance == "ensemble":
        big = obs.repeat(n)
        acts = sample(policy, family, big, noise, steps, "vanilla")
        B = obs.batch
        return acts.view(n, B, *acts.shape[1:]).mean(dim=0)
    if noise.shape[0] != obs.batch:
        raise ValueError(f"noise batch {noise.shape[0]} != obs batch {obs.batch}")
    dtype = kv_dtype(policy, family)
    kv = kv_from_obs(family, obs.keys, obs.values, dtype)
    kv_u = kv_from_obs(family, obs_uncond.keys, obs_uncond.values, dtype) if guidance == "cfg" else None
    dt = -1.0 / steps
    x = noise
    bsize = noise.shape[0]
    for step in range(steps):
        time = 1.0 + step * dt
        t = torch.tensor(time, dtype=torch.float32).expand(bsize)
        if guidance == "vanilla":
            v = velocity(policy, family, obs, x, t, kv)
        elif guidance in ("acg", "incoherent"):
            v_c = velocity(policy, family, obs, x, t, kv) if guidance == "acg" else None
            with incoherent_attention(policy, family, layers):
                v_ic = velocity(policy, family, obs, x, t, kv)
            v = v_ic if guidance == "incoherent" else scale * v_c - (scale - 1.0) * v_ic
        else:  # cfg
            v_c = velocity(policy, family, obs, x, t, kv)
            v_u = velocity(policy, family, obs_uncond, x, t, kv_u)
            v = v_u + scale * (v_c - v_u)
        x = x + dt * v
    return x

"""Checkpoints: what train.py writes and everything else loads.

A checkpoint is a dict saved with torch.save: the EMA weights ("model"), the training state
(weights, optimiser, RNG streams, step) for --resume, and the resolved config as JSON. It is
loaded with weights_only=True, so a checkpoint cannot run code; a file that is not one, a
config from another code version, or weights that do not fit their config get a clear error.
Beside it train.py writes the EMA policy in the field's form, a folder with config.json and
model.safetensors (CACPolicy.save_pretrained); load_policy reads either. At the end: the
pretrained VLM's folder (pretrain.py), config.json + model.safetensors + card.json, and the
loading of its shared parameters into a robot policy (train.py --vlm-init).
"""
import hashlib
import json
import os
import subprocess
from dataclasses import asdict, fields

import torch

from expert import CACPolicy, policy_config, resolved
from vlm import VLMConfig

FORMAT = "nanovla-2"      # checkpoints of another format are refused, with the reason

# Settings that have left the code, with the value the code now fixes: levers that their rule
# rejected (docs/EXPERIMENTS.md names the commit that runs each) and shape details that left
# the command line. A checkpoint or a results record holding one at that value reads as made by
# this code; any other value was made by code this is not.
RETIRED_CONFIG = {"PolicyConfig": {"align_twin": False, "summary_consistency_weight": 0.0, "foresight_weight": 0.0},
                  "VLMConfig": {"spread": False, "word_pieces": 0, "global_norm": False, "foresight": 0}}
RETIRED_FLAGS = {"align_twin": False, "summary_consistency": 0.0, "word_pieces": 0, "word_unk": 0.0,
                 "trust_gate": False, "reword": 0.0, "optimizer": "adamw", "schedule": "cosine", "ema": 0.999,
                 "heads": 4, "mlp_ratio": 2, "stem": [8, 16, 32], "norm_quantile": 0.01,
                 "displace": 0.0, "dagger": 0, "vlm_lr_scale": 1.0,
                 "varied_starts": 0.0, "foresight": 0.0}


def without_retired(d, retired):
    """d less the retired settings it holds at their fixed value; ValueError naming any other."""
    other = {k: d[k] for k in retired if k in d and json.dumps(d[k]) != json.dumps(retired[k])}
    if other:
        raise ValueError(f"made with {other}, which this code no longer has")
    return {k: v for k, v in d.items() if k not in retired}


def save_atomic(obj, path):
    """torch.save to a temp file, then rename: an interrupted save never leaves a torn file
    (train.py removes the temp files a killed save leaves behind)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def git_commit(code=os.path.dirname(os.path.abspath(__file__))):
    """The short hash of the checkout at `code`, "-dirty" if its tracked files changed; None
    outside git. Checkpoints and results records carry it, so a reader can rebuild them."""
    run = lambda *a: subprocess.run(["git", *a], cwd=code, capture_output=True, text=True)
    try:
        head, dirty = run("rev-parse", "--short", "HEAD"), run("status", "--porcelain", "--untracked-files=no")
    except OSError:
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "") if head.returncode == 0 else None


def config_from_json(text):
    """A checkpoint's stored config -> PolicyConfig (expert.policy_config: every field, no other),
    with the retired settings it holds at their fixed value dropped first."""
    d = without_retired(json.loads(text)["policy"], RETIRED_CONFIG["PolicyConfig"])
    d["vlm"] = without_retired(d.get("vlm", {}), RETIRED_CONFIG["VLMConfig"])
    return policy_config(d)


def load_policy(path, device="cpu", expect_run=None, expect_policy=None):
    """-> (EMA policy in eval mode, raw checkpoint dict with its parsed config as "meta"). path: a
    torch checkpoint, or a save_pretrained folder (or its config.json / model.safetensors).
    expect_run (train.py's settings) and expect_policy (a PolicyConfig) guard a resumed run:
    the same flags under other code defaults must not silently switch the model."""
    if os.path.isdir(path) or os.path.basename(path) in ("config.json", "model.safetensors"):
        folder = path if os.path.isdir(path) else os.path.dirname(path) or "."
        policy, meta = CACPolicy.from_pretrained(folder, device)
        return policy, {"meta": meta, "step": meta.get("step"), "commit": meta.get("commit")}
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        ck = torch.load(path, map_location=device, weights_only=True)
    except Exception:            # torch's own message advises weights_only=False: wrong for an unknown file
        raise ValueError(f"{path} is not a torch checkpoint, or it is damaged") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        got = ck.get("format") if isinstance(ck, dict) else None
        raise ValueError(f"{path} is not a {FORMAT} checkpoint" + (f" (its format is {got}: evaluate it at the "
                         "commit that trained it)" if got else ""))
    meta = ck["meta"] = json.loads(ck["config"])
    if expect_run is not None:
        try:
            theirs = without_retired(meta["run"], RETIRED_FLAGS)
        except ValueError as e:
            raise ValueError(f"checkpoint {path} was {e}") from None
        if theirs != json.loads(json.dumps(expect_run)):
            diff = sorted(k for k in set(theirs) | set(expect_run) if theirs.get(k) != expect_run.get(k))
            raise ValueError(f"checkpoint {path} was made with other settings ({', '.join(diff)}): "
                             f"{ {k: theirs.get(k) for k in diff} } vs { {k: expect_run.get(k) for k in diff} }")
    try:
        policy = CACPolicy(config_from_json(ck["config"])).to(device)
    except (ValueError, TypeError) as e:
        raise ValueError(f"checkpoint {path}: {e}; evaluate it at the commit that trained it") from None
    if expect_policy is not None:
        theirs, ours = (json.loads(json.dumps(asdict(c))) for c in (policy.cfg, resolved(expect_policy)))
        if theirs != ours:
            diff = sorted(k for k in ours if theirs.get(k) != ours[k])
            raise ValueError(f"checkpoint {path} has another model config ({', '.join(diff)}); "
                             "use another --out or delete it")
    try:
        policy.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise ValueError(f"checkpoint {path} does not match its own config: {e}") from None
    return policy.eval(), ck

# ------------------------------------------------ a pretrained VLM (pretrain.py writes it, train.py --vlm-init reads it)
VLM_FORMAT = "nanovla-vlm-1"
FRESH = ("queries", "z_head.", "ground.")               # the robot stage's new parameters: never pretrained
ROBOT_FIELDS = ("n_queries", "ground_dim", "latent_dim")  # VLMConfig fields the robot stage sets for itself


def sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def shared_state(vlm):
    """The parameters the robot stage takes over: all of the VLM but its FRESH ones."""
    return {k: v.detach().cpu().contiguous() for k, v in vlm.state_dict().items() if not k.startswith(FRESH)}


def save_pretrained(vlm, folder, card):
    """folder/config.json (the VLMConfig), model.safetensors (shared_state) and card.json (what
    made them, with the weights' sha256), each written whole and then renamed."""
    from safetensors.torch import save_file
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, ".model.safetensors.tmp")
    save_file(shared_state(vlm), tmp, metadata={"format": VLM_FORMAT})
    os.replace(tmp, os.path.join(folder, "model.safetensors"))
    card = {**card, "sha256": sha256(os.path.join(folder, "model.safetensors"))}
    for name, obj in (("config.json", {"vlm": asdict(vlm.cfg), "format": VLM_FORMAT}), ("card.json", card)):
        with open(os.path.join(folder, f".{name}.tmp"), "w") as f:
            json.dump(obj, f, indent=1)
        os.replace(os.path.join(folder, f".{name}.tmp"), os.path.join(folder, name))


def pretrained_config(folder):
    """The VLMConfig stored in folder/config.json; ValueError if it is missing or unreadable."""
    try:
        with open(os.path.join(folder, "config.json")) as f:
            d = json.load(f)
        assert d["format"] == VLM_FORMAT
        vlm = without_retired(d["vlm"], RETIRED_CONFIG["VLMConfig"])
        return VLMConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in vlm.items()})
    except (OSError, ValueError, KeyError, TypeError, AssertionError) as e:
        raise ValueError(f"{folder} holds no pretrained VLM this code reads ({type(e).__name__}: {e})") from None


def load_pretrained(vlm, folder):
    """Copy the pretrained shared parameters into a robot policy's VLM; -> their names. ValueError
    (one line) for a config that differs in anything but the robot's own fields, weights whose
    sha256 is not the card's, or a set of names that is not exactly shared_state's."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    theirs = pretrained_config(folder)
    diff = [f.name for f in fields(VLMConfig) if f.name not in ROBOT_FIELDS
            and getattr(theirs, f.name) != getattr(vlm.cfg, f.name)]
    if diff:
        raise ValueError(f"{folder} was pretrained at another VLM config ({', '.join(diff)}: "
                         f"{ {k: getattr(theirs, k) for k in diff if k != 'vocab'} }); train at its shape or pretrain again")
    path = os.path.join(folder, "model.safetensors")
    try:
        with open(os.path.join(folder, "card.json")) as f:
            expected = json.load(f)["sha256"]
        if sha256(path) != expected:
            raise ValueError(f"{path} is not the file its card.json names (sha256 differs): damaged or replaced")
        weights = load_file(path)
    except (OSError, KeyError, SafetensorError, json.JSONDecodeError) as e:
        raise ValueError(f"{folder}: unreadable pretrained weights ({type(e).__name__}: {e})") from None
    want = shared_state(vlm)
    if set(weights) != set(want) or any(weights[k].shape != want[k].shape for k in want):
        raise ValueError(f"{path} does not hold the shared VLM parameters of this config")
    vlm.load_state_dict(weights, strict=False)
    return sorted(weights)

"""Stage one (pretrain.py, world/corpus.py): the fairness rules, the objectives, the weights'
loading into a robot policy, and both commands at tiny sizes."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import checkpoint as CK
import pretrain as PT
import sim_ur7e
import train as T
from vlm import VLM, VLMConfig
from world import corpus as C
from world import perturbations as P
from world import tasks

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY_VLM = dict(width=32, layers=1)


@pytest.fixture(scope="module")
def scenes():
    part = C.render_scenes(range(PT.CORPUS_SEED0, PT.CORPUS_SEED0 + 12))
    return {"images": torch.from_numpy(part["images"]), "twins": torch.from_numpy(part["twins"]), "facts": part["facts"]}


def test_corpus_scenes_use_only_training_slices_and_training_distractors(monkeypatch):
    """Every perturbation draw of a corpus scene is from a training slice, no scene shows a test
    table texture, and the test distractor kinds never leave their parking spot."""
    splits, draw = [], P.plus_draw
    monkeypatch.setattr(P, "plus_draw", lambda rng, split, *a, **k: splits.append(split) or draw(rng, split, *a, **k))
    env = sim_ur7e.UR7eEnv("pick_place", perturb="plus", plus_p=0.8)
    m, test_mats = env.model, {env.model.material(t).id for t in P.TABLE_TEXTURES["test"]}
    shown = set()
    for s in range(40):
        env.reset(PT.CORPUS_SEED0 + s)
        f = C.random_scene(env, np.random.default_rng(s))
        assert m.geom_matid[env._table] not in test_mats
        for name in P.LAYOUT_DISTRACTORS["test"]:
            a = env._distractor_q[name]
            assert np.allclose(env.data.qpos[a:a + 3], m.qpos0[a:a + 3])
        shown |= {n for n in ("brick", "can") if not np.allclose(env.data.qpos[env._distractor_q[n]:][:3],
                                                                m.qpos0[env._distractor_q[n]:][:3])}
        assert 1 <= f["present"].sum() <= 4
    assert splits and set(splits) == {"train"} and shown == {"brick", "can"}


def test_corpus_text_is_fair_and_fixes_the_tokenizer(scenes):
    """No corpus string is an instruction of the `language` test condition (the env's own test
    instructions are in the banned set), no held-out word of `paraphrase` is in the vocabulary,
    and every word the grammar writes is."""
    banned = C.test_instructions()
    env = sim_ur7e.UR7eEnv("stack", perturb={"language": 1.0}, split="test", render=False)
    for s in range(20):
        env.reset(tasks.TEST_SEED0 + s)
        assert env.instruction in banned
    vocab, held = set(C.vocabulary()), set(C.held_out_words())
    assert held and not held & vocab and set(tasks.instruction_vocabulary("all")) <= vocab
    rng, kinds = np.random.default_rng(0), set()
    for i in range(3000):
        s = C.describe(scenes["facts"][i % 12], rng, banned)
        assert s["text"] not in banned and s["plain"] not in banned
        assert set(s["text"].split()) <= vocab and len(s["text"].split()) <= 16
        kinds.add(C.ANSWERS[s["answer"]] if s["answer"] >= 0 else s["text"].split()[0])
    assert {"yes", "no", "red", "1"} <= kinds and len(kinds) > 15


def tiny_models(**terms):
    torch.manual_seed(0)
    vlm = VLM(VLMConfig(vocab=tuple(C.vocabulary()), ground_dim=0, **TINY_VLM))
    return vlm, PT.Heads(32), PT.PretrainConfig(**{k: terms.get(k, 0.0) for k in ("ground", "answer", "invariance")})


@pytest.mark.parametrize("term", ["ground", "answer", "invariance"])
def test_each_objective_falls_on_a_fixed_batch(scenes, term):
    vlm, heads, cfg = tiny_models(**{term: 1.0})
    batch = PT.make_batch(scenes, torch.arange(12), vlm, np.random.default_rng(0), torch.Generator().manual_seed(0),
                          kind="question" if term == "answer" else None)
    opt = torch.optim.Adam(list(vlm.parameters()) + list(heads.parameters()), 3e-3)
    first = None
    for _ in range(40):
        loss, terms = PT.losses(vlm, heads, batch, cfg)
        assert set(terms) == {term}
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.7 * first, (first, loss.item())


def test_the_twin_term_sends_no_gradient_into_its_clean_side(scenes):
    vlm, _, _ = tiny_models()
    twin_side = VLM(vlm.cfg)
    twin_side.load_state_dict(vlm.state_dict())
    b = PT.make_batch(scenes, torch.arange(6), vlm, np.random.default_rng(0))
    out = vlm(b["images"], b["text"], b["state"])
    ref = twin_side(b["twins"], b["plain"], b["state"])          # built with grad on purpose
    PT.invariance_loss(out, ref, PT.n_image_tokens(vlm.cfg)).backward()
    assert all(p.grad is None for p in twin_side.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in vlm.parameters())


def test_loading_takes_exactly_the_shared_parameters_and_refuses_a_mismatch(tmp_path):
    vlm, _, _ = tiny_models()
    CK.save_pretrained(vlm, str(tmp_path), {"what": "a test"})
    torch.manual_seed(1)
    robot = VLM(VLMConfig(vocab=tuple(C.vocabulary()), ground_dim=9, **TINY_VLM))
    fresh = {k: v.clone() for k, v in robot.state_dict().items()}
    names = CK.load_pretrained(robot, str(tmp_path))
    assert names == sorted(k for k in fresh if not k.startswith(CK.FRESH)) and len(names) > 20
    for k, v in robot.state_dict().items():
        assert torch.equal(v, vlm.state_dict()[k] if k in names else fresh[k]), k
    with pytest.raises(ValueError, match="another VLM config.*width"):
        CK.load_pretrained(VLM(VLMConfig(vocab=tuple(C.vocabulary()), width=48, layers=1)), str(tmp_path))
    with pytest.raises(ValueError, match="vocab"):
        CK.load_pretrained(VLM(VLMConfig(vocab=("stack", "the"), **TINY_VLM)), str(tmp_path))
    path = tmp_path / "model.safetensors"
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="sha256"):
        CK.load_pretrained(robot, str(tmp_path))


def test_train_fine_tunes_from_a_pretrained_folder_and_refuses_a_wrong_shape(tmp_path):
    """--vlm-init FOLDER: the run starts from its weights (logged, and in the run's settings), and
    a folder of another shape is one line, exit 2, before any demo is made."""
    vlm, _, _ = tiny_models()
    folder = str(tmp_path / "pre")
    CK.save_pretrained(vlm, folder, {})
    tiny = ["--task", "stack", "--demos", "2", "--oat-steps", "5", "--batch-size", "4", "--width", "32", "--layers",
            "1", "--eval-episodes", "0", "--steps", "2", "--out", str(tmp_path / "o"), "--data", str(tmp_path / "d")]
    r = subprocess.run([sys.executable, "train.py", *tiny, "--vlm-init", folder, "--width", "48"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "width" in r.stderr
    assert not os.path.exists(tmp_path / "d")
    T.main(tiny + ["--vlm-init", folder])
    ck = torch.load(tmp_path / "o" / "stack_cac" / "ckpt.pt", weights_only=True)
    meta = json.loads(ck["config"])
    assert meta["run"]["vlm_init"] == folder and tuple(meta["policy"]["vlm"]["vocab"]) == tuple(C.vocabulary())


def test_pretrain_command_at_tiny_size(tmp_path):
    """python pretrain.py: corpus, steps, the card (with the weights' sha256 and the held-out
    figures), the refusal to overwrite without a word, --resume, and --eval's records."""
    out = str(tmp_path / "pre")
    cmd = [sys.executable, os.path.join(ROOT, "pretrain.py"), "--scenes", "20", "--steps", "2", "--batch-size", "4",
           "--eval-scenes", "2", "--out", out, "--data", str(tmp_path / "d")]
    r = subprocess.run(cmd, cwd=str(tmp_path), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    card = json.load(open(os.path.join(out, "card.json")))
    assert card["sha256"] == CK.sha256(os.path.join(out, "model.safetensors")) and card["steps"] == 2
    assert set(card["held_out"]) == set(PT.CONDITIONS) and "--scenes 20" in card["command"]
    again = subprocess.run(cmd, cwd=str(tmp_path), capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "--resume" in again.stderr
    r = subprocess.run(cmd[:-4] + ["--steps", "3", "--out", out, "--data", str(tmp_path / "d"), "--resume"],
                       cwd=str(tmp_path), capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "was made with" in r.stderr      # another --steps: not the same run
    r = subprocess.run([sys.executable, cmd[1], "--eval", "--out", out, "--eval-scenes", "2"], cwd=str(tmp_path),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and os.path.exists(tmp_path / "results" / "pretrain_pre.png"), r.stderr[-2000:]


def test_a_diverged_mix_stops_with_one_line_before_any_step_on_it(tmp_path, monkeypatch, capsys):
    """A non-finite loss (the grounding term's leave-one-out overflowed so) stops the run with exit
    2 before the optimiser steps on it, so no later checkpoint holds NaN weights."""
    stepped = []

    def fake_losses(vlm, heads, batch, cfg, step):
        loss = sum(p.sum() * 0 for p in vlm.parameters()) + (float("inf") if step >= 2 else 1.0)
        return loss, {"invariance": loss}
    monkeypatch.setattr(PT, "make_batch", lambda *a, **k: None)
    monkeypatch.setattr(PT, "losses", fake_losses)
    monkeypatch.setattr(PT, "vlm_config", lambda: VLMConfig(**TINY_VLM))
    monkeypatch.setattr(torch.optim.AdamW, "step", lambda self, *a, **k: stepped.append(1))
    with pytest.raises(SystemExit) as e:
        PT.train(PT.PretrainConfig(steps=10, batch_size=2), {"images": torch.zeros(4)}, str(tmp_path / "ck.pt"),
                 False, print)
    assert e.value.code == 2 and len(stepped) == 2
    assert "the loss is inf at step 3 (invariance inf)" in capsys.readouterr().err


def test_feature_probe_reads_what_features_hold_and_not_what_they_lack():
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import feature_probe
    g = torch.Generator().manual_seed(0)
    feats, w = torch.randn(3000, 24, generator=g), torch.randn(24, 3, generator=g)
    y = feats @ w
    y = (y - y.mean(0)) / y.std(0)
    held = feature_probe.probe(feats[:2500], y[:2500], feats[2500:], y[2500:], steps=600)
    blind = feature_probe.probe(torch.randn(2500, 24, generator=g), y[:2500], torch.randn(500, 24, generator=g), y[2500:],
                                steps=600)
    assert held.mean() < 0.05 and blind.mean() > 0.9               # linear in the features: found; noise: the constant


def test_shrink_perturb_mixes_every_shared_tensor_and_stays_loadable(tmp_path):
    """The warm-start control (benchmarks/shrink_perturb.py): each shared tensor becomes exactly
    shrink * pretrained + perturb * the seeded fresh init, and the folder loads like pretrain.py's."""
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    from shrink_perturb import shrink_perturb
    vlm, _, _ = tiny_models()
    src, out = str(tmp_path / "src"), str(tmp_path / "out")
    CK.save_pretrained(vlm, src, {})
    names = shrink_perturb(src, out, shrink=0.25, perturb=0.5, seed=3)
    torch.manual_seed(3)
    fresh = VLM(vlm.cfg).state_dict()
    robot = VLM(vlm.cfg)
    assert CK.load_pretrained(robot, out) == names
    mixed, theirs = robot.state_dict(), vlm.state_dict()
    for k in names:
        if theirs[k].is_floating_point():
            assert torch.allclose(mixed[k], 0.25 * theirs[k] + 0.5 * fresh[k], atol=1e-6), k
    assert not torch.allclose(mixed["stem.film_text.0.weight"], theirs["stem.film_text.0.weight"])

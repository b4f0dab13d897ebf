"""End to end: tiny demos -> OAT -> policy -> checkpoint -> resume -> eval; bad input; DDP."""
import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import demos
import eval as E
import rollout as R
import train as T
from checkpoint import load_policy
from expert import CACPolicy
from vlm import augment_images

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--task", "stack", "--demos", "2", "--oat-steps", "5", "--batch-size", "4", "--width", "32",
        "--layers", "1", "--eval-episodes", "0"]


@pytest.fixture(autouse=True)
def save_often(monkeypatch):
    """A checkpoint every 3 steps, so that a tiny run has one to resume from mid-run."""
    monkeypatch.setattr(T, "SAVE_EVERY", 3)


# Rarely a torchrun launch aborts a gloo rank with "terminate called without an active
# exception" (SIGABRT): once in CI, once in ~200 launches of the DDP step here, not reproduced
# under load or with injected delays, so where it happens is not pinned down. That crash is not
# what these tests check, so such a launch is retried once; any other failure, or the same abort
# twice in a row, fails the test.
GLOO_ABORT = "terminate called without an active exception"


def torchrun(args):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2"] + args
    for _ in range(2):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
        if r.returncode == 0 or GLOO_ABORT not in r.stderr:
            break
    assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    T.main(TINY + ["--steps", "1", "--data", str(d), "--out", str(d / "warmup")])   # builds the caches
    return d


def _weights(path):
    return torch.load(path, weights_only=True)["model"]


def test_resume_continues_to_the_same_result(data_dir, tmp_path, monkeypatch):
    common = TINY + ["--steps", "6", "--data", str(data_dir)]
    T.main(common + ["--out", str(tmp_path / "a")])
    real_lr = T.lr_at

    def interrupt(step, args):
        if step == 3:
            raise KeyboardInterrupt
        return real_lr(step, args)
    monkeypatch.setattr(T, "lr_at", interrupt)
    with pytest.raises(KeyboardInterrupt):
        T.main(common + ["--out", str(tmp_path / "b")])
    monkeypatch.setattr(T, "lr_at", real_lr)
    ck_b = tmp_path / "b" / "stack_cac" / "ckpt.pt"
    assert torch.load(ck_b, weights_only=True)["step"] == 3
    T.main(common + ["--out", str(tmp_path / "b"), "--resume"])
    wa, wb = _weights(tmp_path / "a" / "stack_cac" / "ckpt.pt"), _weights(ck_b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    log = [json.loads(line) for line in open(tmp_path / "a" / "stack_cac" / "log.jsonl")]
    assert log[-1]["step"] == 6 and {"l_act", "l_align", "loss", "lr", "gate", "step_ms"} <= set(log[-1])


def test_checkpoint_errors_are_clear(data_dir, tmp_path, capsys):
    out = tmp_path / "run"
    T.main(TINY + ["--steps", "3", "--data", str(data_dir), "--out", str(out)])
    ck = out / "stack_cac" / "ckpt.pt"
    good = torch.load(ck, weights_only=True)
    capsys.readouterr()
    with pytest.raises(SystemExit):
        T.main(TINY + ["--steps", "3", "--width", "64", "--data", str(data_dir), "--out", str(out), "--resume"])
    assert "other settings (width)" in capsys.readouterr().err
    # Resuming with the same flags under other code defaults must refuse, not switch the model.
    meta = json.loads(good["config"])
    meta["policy"]["align_weight"] = 0.2
    torch.save({**good, "config": json.dumps(meta)}, ck)
    with pytest.raises(SystemExit):
        T.main(TINY + ["--steps", "3", "--data", str(data_dir), "--out", str(out), "--resume"])
    assert "another model config" in capsys.readouterr().err
    # A checkpoint of a retired lever's run is not this code's run, whatever its other flags.
    meta = json.loads(good["config"])
    meta["run"]["optimizer"] = "muon"
    torch.save({**good, "config": json.dumps(meta)}, ck)
    with pytest.raises(SystemExit):
        T.main(TINY + ["--steps", "3", "--data", str(data_dir), "--out", str(out), "--resume"])
    assert "no longer has" in capsys.readouterr().err
    torch.save({**good, "format": "nanovla-1"}, ck)                 # what older code wrote
    with pytest.raises(ValueError, match="its format is nanovla-1: evaluate it at the commit"):
        load_policy(str(ck))
    ck.write_bytes(ck.read_bytes()[:1000])                       # a torn file
    with pytest.raises(ValueError, match="not a torch checkpoint, or it is damaged"):
        load_policy(str(ck))
    bad = tmp_path / "evil.pt"
    torch.save({"format": "nanovla-2", "config": "{}", "model": {}, "x": object()}, bad)
    with pytest.raises(ValueError, match="not a torch checkpoint"):   # weights_only refuses arbitrary objects
        load_policy(str(bad))
    with pytest.raises(FileNotFoundError):
        load_policy(str(tmp_path / "nothere.pt"))
    assert good["commit"] is None or good["commit"].split("-")[0].isalnum()   # the commit that trained it


def test_same_weights_whether_the_caches_existed_or_not(tmp_path):
    """A fresh clone's first run builds the demo and tokenizer caches, later runs load them:
    both must train the same policy. An interrupted save's temp files go on the next run."""
    args = TINY + ["--steps", "3", "--data", str(tmp_path / "data")]
    T.main(args + ["--out", str(tmp_path / "build")])
    stale = tmp_path / "load" / "stack_cac" / "ckpt.pt.tmp123"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"half a checkpoint")
    T.main(args + ["--out", str(tmp_path / "load")])
    a, b = _weights(tmp_path / "build" / "stack_cac" / "ckpt.pt"), _weights(tmp_path / "load" / "stack_cac" / "ckpt.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not stale.exists()


def test_chunks_are_padded_with_the_last_action_and_masked():
    acts = np.arange(7 * 2, dtype=np.float32).reshape(7, 2)
    data = {"episode": np.array([0, 0, 0, 1, 1, 1, 1]), "actions": acts}
    chunks, mask = demos.make_chunks(data, 4)
    assert chunks.shape == (7, 4, 2) and mask.shape == (7, 4)
    assert torch.equal(chunks[0], torch.from_numpy(acts[[0, 1, 2, 2]]))        # episode 0 ends at frame 2
    assert mask[0].tolist() == [True, True, True, False] and mask[2].tolist() == [True, False, False, False]
    assert torch.equal(chunks[3], torch.from_numpy(acts[3:7])) and mask[3].all()
    assert torch.equal(chunks[6], torch.from_numpy(acts[[6, 6, 6, 6]]))         # never reads the next episode


def assert_same_outcomes(a, b):
    """The same episodes: every discrete field equal. Not where the block ended (goal_cm): one
    process with two threads and one with one sum the model's floats in another order, and
    over 100 steps of an untrained policy pushing blocks that moves them by centimetres."""
    drop = lambda outcomes: [{k: v for k, v in o.items() if k != "goal_cm"} for o in outcomes]
    assert drop(a) == drop(b)


def test_eval_cli_writes_table_and_videos(data_dir, tmp_path, capsys):
    out = tmp_path / "o"
    T.main(TINY + ["--steps", "2", "--data", str(data_dir), "--out", str(out)])
    E.main(["--out", str(out), "--episodes", "3", "--lockstep", "2", "--video", "--perturb", "noise=0.5",
            "--n-action-steps", "4"])
    rows = json.load(open(out / "eval_noise0.5.json"))
    assert rows[0]["episodes"] == 3 and 0 <= rows[0]["ci95"][0] <= rows[0]["ci95"][1] <= 1
    assert [o["seed"] for o in rows[0]["outcomes"]] == [E.TEST_SEED0 + i for i in range(3)]
    # Two groups (2 + 1 episodes), each seeding its own flow noise: one process gives the same episodes.
    E.main(["--out", str(out), "--episodes", "3", "--lockstep", "2", "--perturb", "noise=0.5", "--n-action-steps", "4",
            "--workers", "1"])
    assert_same_outcomes(json.load(open(out / "eval_noise0.5.json"))[0]["outcomes"], rows[0]["outcomes"])
    assert rows[0]["n_action_steps"] == 4
    beside = json.load(open(out / "stack_cac" / f"eval_noise0.5_seed{E.TEST_SEED0}.json"))   # kept per checkpoint
    assert beside["checkpoint"] == rows[0]["checkpoint"]
    assert_same_outcomes(beside["outcomes"], rows[0]["outcomes"])
    table = (out / "eval_noise0.5.md").read_text()
    r = rows[0]
    assert f"Stacking SR {r['success']:.0%} [{r['ci95'][0]:.0%}, {r['ci95'][1]:.0%}]" in table   # what the records hold
    assert "failures by the phase they ended in" in capsys.readouterr().out        # an untrained policy fails
    from PIL import Image
    gif, = (out / "stack_cac").glob("rollout_failure_seed*.gif")                   # one failure; no success to show
    seed = int(gif.stem.split("seed")[1])
    steps = next(o["steps"] for o in rows[0]["outcomes"] if o["seed"] == seed)
    with Image.open(gif) as im:                                                     # every step of that episode
        assert im.n_frames == steps and im.size == (256, 128)
    for argv, says in ((["--perturb", "gravity=1"], "unknown perturbation"), (["--n-action-steps", "11"], "choose 1..10"),
                       (["--seed", "0", "--episodes", "1"], "overlap")):        # training seeds are 0..N-1 for --seed 0
        capsys.readouterr()
        with pytest.raises(SystemExit) as e:
            E.main(["--out", str(out), *argv])
        assert e.value.code == 2 and says in capsys.readouterr().err


def test_outcomes_say_where_the_named_block_ended():
    class Scripted:                                   # the scripted expert behind the policy interface
        cfg = dataclasses.make_dataclass("Cfg", [("n_action_steps", int, 1)])()

        def obs_to_batch(self, obs_list):
            return obs_list

        def predict_action_chunk(self, obs_list, return_stats, z):
            chunk = np.stack([x.act(o) for x, o in zip(self.experts, obs_list)])[:, None]      # (B, 1, A)
            return torch.from_numpy(chunk), []
    envs = [E.sim_ur7e.UR7eEnv("stack")]
    policy = Scripted()
    policy.experts = [E.sim_ur7e.ScriptedExpert(envs[0])]
    results, _, _ = R.rollout_group(policy, envs, E.TEST_SEED0)
    assert results[0]["success"] and results[0]["phase"] == "drop" and results[0]["goal_cm"] < 2.5
    envs[0].close()


def test_sensitivity_catches_a_policy_that_ignores_its_cameras(data_dir, tmp_path):
    out = tmp_path / "s"
    T.main(TINY + ["--steps", "2", "--data", str(data_dir), "--out", str(out)])
    policy, _ = load_policy(str(out / "stack_cac" / "ckpt.pt"))
    with torch.no_grad():
        for prm in policy.parameters():          # a policy whose every input path is open
            prm.add_(torch.randn_like(prm) * 0.1)
    seeing = R.sensitivity(policy, "stack", n=4)
    assert seeing["front"] > 0.1 and seeing["wrist"] > 0.1          # another episode's image moves the path > 1 mm
    with torch.no_grad():
        policy.vlm.stem.convs[0].weight[:, :3].zero_()  # cut the RGB input: every image gives the same tokens
    blind = R.sensitivity(policy, "stack", n=4)
    assert blind["front"] < 1e-6 and blind["wrist"] < 1e-6 and blind["noise"] > 0 and blind["instruction"] > 0


def test_cli_rejects_unknown_choices(capsys):
    for bad in (["--task", "juggle"], ["--variant", "fancy"], ["--device", "tpu"]):
        with pytest.raises(SystemExit):
            T.parse_args(bad)
        assert "choose from" in capsys.readouterr().err


def test_the_consistency_default_follows_the_task_and_applies_only_where_a_latent_path_reads_it():
    weight = lambda *flags: T.parse_args(list(flags)).consistency
    assert weight("--task", "pick_place") == T.CONSISTENCY["pick_place"] != weight("--task", "stack") > 0
    assert weight("--task", "all") == T.CONSISTENCY["all"]
    assert [T.parse_args(["--task", t]).steps for t in ("stack", "pick_place", "all")] == [6000, 6000, 12000]
    assert T.parse_args(["--task", "all", "--steps", "300"]).steps == 300
    assert weight("--task", "pick_place", "--variant", "baseline") == 0.0      # no latent queries to pull
    assert weight("--task", "pick_place", "--setting", "clean") == 0.0         # no twins without perturbed scenes
    assert weight("--task", "stack", "--consistency", "0.5") == 0.5


@pytest.mark.parametrize("flag, value", [("--steps", "-5"), ("--steps", "0"), ("--demos", "0"), ("--batch-size", "0"),
                                         ("--oat-steps", "-1"), ("--plus-p", "-0.1"), ("--lr", "-0.001"), ("--steps", "many"),
                                         ("--plus-p", "1.5"), ("--mem-self-frac", "2"), ("--latent-horizon", "0"),
                                         ("--eval-episodes", "-1")])
def test_train_refuses_out_of_range_numbers_in_one_line_before_any_work(flag, value, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        T.main(["--out", str(tmp_path / "out"), "--data", str(tmp_path / "data"), flag, value])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.count("\n") == 0 and flag in err and value in err, err
    assert not (tmp_path / "out").exists() and not (tmp_path / "data").exists()        # no work started


def run_cli(*argv):
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_bad_command_lines_end_in_one_plain_line_and_exit_2(tmp_path):
    (tmp_path / "junk.pt").write_text("not a checkpoint at all")
    for argv, says in ((["train.py", "--task", "stack", "--steps", "-5", "--out", str(tmp_path / "o")], "--steps must be >= 1"),
                       (["eval.py", "--checkpoint", str(tmp_path / "nothere.pt")], "no checkpoint at"),
                       (["eval.py", "--checkpoint", str(tmp_path / "junk.pt")], "is not a torch checkpoint")):
        r = run_cli(*argv)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and says in lines[0], r.stderr
        assert "Traceback" not in r.stderr and "weights_only" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_one_demo_trains_and_a_scene_set_the_expert_never_finishes_is_one_line(tmp_path, monkeypatch, capsys):
    T.main([a if a != "2" else "1" for a in TINY] + ["--steps", "1", "--data", str(tmp_path), "--out", str(tmp_path / "o")])
    assert (tmp_path / "o" / "stack_cac" / "ckpt.pt").exists()                # one scene: one worker, not an empty second
    assert demos.finish_demos({k: [] for k in demos.FRAME_KEYS + demos.EPISODE_KEYS + ("twin_images",)}, False) is None

    def none_finished(args, log):
        raise ValueError("the scripted expert finished none of its 1 scenes: ask for more --demos")
    monkeypatch.setattr(T, "load_or_make_demos", none_finished)
    with pytest.raises(SystemExit) as e:
        T.main(TINY + ["--steps", "1", "--data", str(tmp_path), "--out", str(tmp_path / "o2")])
    assert e.value.code == 2 and "demos: the scripted expert finished none" in capsys.readouterr().err


def test_wilson_interval():
    lo, hi = R.wilson(9, 10)
    assert 0.59 < lo < 0.61 and 0.98 < hi < 0.99
    assert R.wilson(0, 10)[0] == 0.0


def test_torchrun_two_cpu_processes(data_dir, tmp_path):
    r = torchrun(["--master_port", "29517", os.path.join(ROOT, "train.py")] + TINY
                 + ["--steps", "3", "--data", str(data_dir), "--out", str(tmp_path)])
    assert "on 2 x cpu" in r.stdout
    ck = torch.load(tmp_path / "stack_cac" / "ckpt.pt", weights_only=True)
    assert ck["step"] == 3 and len(ck["rng"]) == 2
    assert not torch.equal(ck["rng"][0], ck["rng"][1])             # each rank draws its own half of the batch


def test_ddp_gradient_is_the_global_batch_gradient(tmp_path):
    """Why DDP gives one process's model quality at the same global batch: its averaged gradient
    is the gradient of the global batch's mean loss (same samples, same noise draws)."""
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    import ddp_step
    torchrun(["--master_port", "29518", os.path.join(ROOT, "tests", "ddp_step.py"), str(tmp_path / "grads.pt")])
    ddp = torch.load(tmp_path / "grads.pt", weights_only=True)
    policy, batch = ddp_step.tiny_policy(), ddp_step.global_batch()
    for rank in range(2):
        torch.manual_seed(100 + rank)
        (policy(ddp_step.half(batch, rank))[1] / 2).backward()
    ref = {n: p.grad for n, p in policy.named_parameters() if p.grad is not None}
    assert ref.keys() == ddp.keys() and len(ref) > 20
    for n in ref:
        assert torch.allclose(ddp[n], ref[n], rtol=1e-4, atol=1e-6), n
    torch.manual_seed(7)                                    # a different noise draw gives another gradient
    other = ddp_step.tiny_policy()
    other(batch)[1].backward()
    assert not all(torch.allclose(p.grad, ref[n], rtol=1e-4, atol=1e-6) for n, p in other.named_parameters() if n in ref)


def test_shift_augmentation_is_an_edge_padded_crop_per_image():
    images = torch.randint(0, 256, (8, 2, 10, 12, 3), dtype=torch.uint8)
    out = augment_images(images, torch.Generator().manual_seed(1), pad=3)
    shifts = set()
    for b in range(8):
        for v in range(2):
            padded = np.pad(images[b, v].numpy(), ((3, 3), (3, 3), (0, 0)), mode="edge")
            crops = [(dy, dx) for dy in range(7) for dx in range(7)
                     if np.array_equal(padded[dy:dy + 10, dx:dx + 12], out[b, v].numpy())]
            assert crops, "each output must be one crop of its own edge-padded image"
            shifts.add(crops[0])
    assert len(shifts) > 4                                               # and the shifts differ


def test_paper_pure_flags_switch_off_film_and_the_summary_path(data_dir, tmp_path):
    out = tmp_path / "pure"
    T.main(TINY + ["--steps", "1", "--no-film", "--no-summary-adaln", "--data", str(data_dir), "--out", str(out)])
    policy, _ = load_policy(str(out / "stack_cac" / "ckpt.pt"))
    assert not policy.vlm.cfg.film and not hasattr(policy.vlm.stem, "film")
    assert not policy.cfg.summary_adaln and policy.expert.obs_in is None
    with_summary = CACPolicy(dataclasses.replace(policy.cfg, summary_adaln=True))
    t, summary = torch.full((2,), 0.5), torch.randn(2, 3 * 32)
    for p, reads in ((policy, False), (with_summary, True)):
        with torch.no_grad():
            p.expert.layers[0].ada.weight.normal_()            # zero-initialised: open it
        a, b = p.expert.modulation(t, summary)[0][0], p.expert.modulation(t, 0 * summary)[0][0]
        assert torch.equal(a, b) != reads


def test_plus_setting_trains_on_perturbed_scenes_and_the_suite_reports_every_condition(tmp_path, capsys):
    out, data = tmp_path / "p", tmp_path / "data"
    T.main(TINY + ["--demos", "4", "--steps", "2", "--setting", "plus", "--data", str(data), "--out", str(out)])
    demos = np.load(next(data.glob("demos_stack_plus_*.npz")))
    assert any(p for p in demos["perturbed"])                                   # some scenes were perturbed
    E.main(["--out", str(out), "--episodes", "1", "--suite", "plus"])
    rec = json.load(open(out / "eval_suite_plus.json"))[0]
    assert json.load(open(out / "stack_cac" / f"eval_suite_plus_seed{E.TEST_SEED0}.json")) == rec
    assert rec["setting"] == "plus-trained" and set(rec["conditions"]) == set(E.SUITE)
    assert all(len(c["outcomes"]) == 1 for c in rec["conditions"].values())
    E.main(["--out", str(out), "--episodes", "1", "--suite", "plus", "--workers", "1"])   # one process
    alone = json.load(open(out / "eval_suite_plus.json"))[0]
    assert E.parse_args([]).workers == min(2, os.cpu_count() or 1)
    for a, b in zip(alone["conditions"].values(), rec["conditions"].values()):
        assert_same_outcomes(a["outcomes"], b["outcomes"])
    table = (out / "eval_suite_plus.md").read_text()
    assert all(col in table for col in ("Camera", "Robot", "Language", "Light", "Background", "Noise", "Layout",
                                        "Avg.", "Unseen words", "Combined", "Grounding"))
    with pytest.raises(SystemExit):
        E.main(["--out", str(out), "--suite", "plus", "--perturb", "noise=1"])
    assert "drop --perturb" in capsys.readouterr().err


def test_coarse_to_fine_figure_finds_the_runs_tokenizer(data_dir, tmp_path):
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import coarse_to_fine
    out = tmp_path / "c"
    T.main(TINY + ["--steps", "1", "--data", str(data_dir), "--out", str(out)])
    ckpt = str(out / "stack_cac" / "ckpt.pt")
    coarse_to_fine.main(["--checkpoint", ckpt, "--data", str(data_dir), "--png", str(tmp_path / "c.png")])
    import matplotlib.pyplot as plt
    for ax in plt.gcf().axes:                          # per frame: the demo and three decodes of 10 actions
        assert [ln.get_label() for ln in ax.lines] == ["demo", "OAT k=2", "OAT k=8", "OAT(z_hat)"]
        assert all(len(ln.get_xdata()) == 10 for ln in ax.lines)
        assert not np.allclose(ax.lines[0].get_ydata(), ax.lines[3].get_ydata())   # an untrained z_hat is off
    from PIL import Image
    with Image.open(tmp_path / "c.png") as im:                     # the figure itself, drawn from those lines
        assert im.size[0] > 300 and len(np.unique(np.asarray(im.convert("L")))) > 10
    with pytest.raises(SystemExit, match="no tokenizer"):
        coarse_to_fine.main(["--checkpoint", ckpt, "--data", str(tmp_path), "--png", str(tmp_path / "d.png")])


def test_latent_probe_reads_the_oracle_code_only_where_the_variant_reads_latents(data_dir, tmp_path):
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import latent_probe
    paths = {}
    for variant in ("cac", "baseline"):
        T.main(TINY + ["--steps", "1", "--variant", variant, "--data", str(data_dir), "--out", str(tmp_path)])
        paths[variant] = str(tmp_path / f"stack_{variant}" / "ckpt.pt")
    policy, _ = load_policy(paths["cac"])
    frames = latent_probe.probe_frames("stack", None, 1, E.TEST_SEED0, 10)
    b = policy.obs_to_batch([f[0] for f in frames[:3]])
    noise, z = torch.randn(3, 10, 5), torch.rand(3, 8, 4) * 2 - 1
    for layer in policy.expert.layers:                  # open the gate so that the latents matter
        torch.nn.init.constant_(layer.cac.w_g.bias, 5.0)
    assert not torch.allclose(policy.predict_action_chunk(b, noise=noise), policy.predict_action_chunk(b, noise=noise, z=z))
    out = str(tmp_path / "probe")
    latent_probe.main(["--checkpoint", paths["cac"], paths["baseline"], "--data", str(data_dir), "--episodes", "1",
                       "--out", out])
    recs = {r["variant"]: r["conditions"] for r in json.load(open(out + ".json"))["records"]}
    assert set(recs["cac"]) == {"Clean", *E.DIMENSIONS}
    assert all(c["frames"] > 0 and c["z_err"] >= 0 and c["cm_z_oat"] > 0 for c in recs["cac"].values())
    assert all(c["z_err"] is None and c["cm_z_oat"] is None and c["cm_z_hat"] > 0 for c in recs["baseline"].values())
    assert "| cac - baseline | paired |" in open(out + ".md").read()
    import latent_closed_loop as C                    # closed loop: the latent path cut, or read from the clean view
    cut = C.cut_latent_path(policy)
    assert torch.allclose(cut.predict_action_chunk(b, noise=noise), cut.predict_action_chunk(b, noise=noise, z=z))
    C.main(["--checkpoint", paths["cac"], "--conditions", "Clean", "Light", "--episodes", "2", "--out", out + "_c"])
    recs = json.load(open(out + "_c.json"))["records"]
    assert set(recs[0]) >= {"deployed", "cut", "swapped"} and "clean-view" not in recs[0] and len(recs[0]["cut"]) == 2
    seeds = lambda outcomes: [o["seed"] for o in outcomes]
    assert seeds(recs[1]["clean-view"]) == seeds(recs[1]["deployed"]) == [E.TEST_SEED0, E.TEST_SEED0 + 1]  # paired
    twin = C.LatentSource(policy, [E.sim_ur7e.UR7eEnv("stack", perturb={"lighting": 1.0})], "clean-view")
    obs, _ = twin.envs[0].reset(seed=E.TEST_SEED0)
    clean_env = E.sim_ur7e.UR7eEnv("stack")
    clean, _ = clean_env.reset(seed=E.TEST_SEED0)               # the same scene, unperturbed
    assert np.array_equal(twin.clean_obs(1)[0]["images"], clean["images"]) and not np.array_equal(obs["images"], clean["images"])
    C.main(["--checkpoint", paths["cac"], "--conditions", "Clean", "--interventions", "held-gate", "--episodes", "2",
            "--calibration", "1", "--out", out + "_h"])
    held = json.load(open(out + "_h.json"))["records"][0]
    assert seeds(held["held-gate"]) == seeds(held["deployed"]) == [E.TEST_SEED0, E.TEST_SEED0 + 1]
    with pytest.raises(SystemExit, match="no path to intervene"):
        C.main(["--checkpoint", paths["baseline"], "--episodes", "1", "--out", out + "_c"])


def test_minutes_budget_sets_the_steps_and_a_resumed_run_keeps_them(data_dir, tmp_path, capsys):
    out = tmp_path / "m"
    T.main(TINY + ["--minutes", "0.25", "--data", str(data_dir), "--out", str(out)])
    printed = capsys.readouterr().out
    steps = int(printed.split("budget: 0.25 min in all: ")[1].split(" policy steps")[0])
    ck = torch.load(out / "stack_cac" / "ckpt.pt", weights_only=True)
    assert steps >= 10 and ck["step"] == steps and json.loads(ck["config"])["run"]["steps"] == steps
    T.main(TINY + ["--minutes", "0.25", "--data", str(data_dir), "--out", str(out), "--resume"])
    assert "(the checkpoint's)" in capsys.readouterr().out               # resumed: the same steps, none left
    with pytest.raises(SystemExit):
        T.main(TINY + ["--minutes", "0.0001", "--data", str(data_dir), "--out", str(tmp_path / "n")])
    assert "leaves no time to train" in capsys.readouterr().err


def test_minutes_adds_a_fixed_steps_run_as_its_own_point_and_plots_one_commit(data_dir, tmp_path, monkeypatch):
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import minutes
    out, js = tmp_path / "f", tmp_path / "m.json"
    T.main(TINY + ["--steps", "3", "--data", str(data_dir), "--out", str(out)])
    ckpt = str(out / "stack_cac" / "ckpt.pt")
    monkeypatch.setattr(sys, "argv", ["minutes.py", "--add-run", ckpt, "--episodes", "2", "--json", str(js)])
    minutes.main()
    rec, = json.load(open(js))
    assert rec["budget_min"] is None and rec["steps"] == 3 and rec["policy_min"] > 0
    assert [o["seed"] for o in rec["outcomes"]] == [500000, 500001]            # validation episodes
    for commit, drawn in (("not-a-commit", False), (rec["commit"], True)):
        png = tmp_path / f"{commit}.png"
        monkeypatch.setattr(sys, "argv", ["minutes.py", "--plot-only", "--json", str(js), "--commit", commit,
                                          "--png", str(png)])
        minutes.main()
        assert png.exists() == drawn
    import matplotlib.pyplot as plt
    bars, = plt.gcf().axes[0].containers                              # one errorbar: this run's minutes and success
    line = bars.lines[0]
    assert list(line.get_xdata()) == [rec["policy_min"]] and list(line.get_ydata()) == [100 * rec["success"]]
    assert [t.get_text() for t in plt.gcf().axes[0].texts] == ["3"]   # labelled by its steps


def test_expected_success_interpolates_the_budget_curve_of_the_same_recipe(tmp_path):
    import runtime
    run = vars(T.parse_args(TINY))
    rec = {"task": "stack", "recipe": json.loads(json.dumps(runtime.recipe_of(run))), "machine": "CPU X, 2 threads"}
    curve = [dict(rec, budget_min=5, steps=1000, success=0.5), dict(rec, budget_min=10, steps=2000, success=0.9),
             dict(rec, budget_min=10, steps=2200, success=0.7), dict(rec, task="pick_place", budget_min=5, steps=1500,
                                                                     success=0.1)]
    path = tmp_path / "minutes.json"
    path.write_text(json.dumps(curve))
    y, machine = runtime.expected_success("stack", 1550, dict(run, seed=3, steps=9), str(path))   # seeds averaged
    assert abs(y - 0.65) < 1e-9 and machine.startswith("CPU X")
    assert runtime.expected_success("stack", 900, run, str(path)) is None                     # outside the curve
    assert runtime.expected_success("stack", 1550, dict(run, width=64), str(path)) is None    # another recipe
    assert runtime.expected_success("pick_place", 1550, run, str(path)) is None               # one point only
    newer = dict(run, new_flag=0)                                     # a flag added after the curve, at its default
    assert runtime.expected_success("stack", 1550, newer, str(path)) is None
    assert runtime.expected_success("stack", 1550, newer, str(path), defaults={"new_flag": 0})[0] == y
    assert runtime.expected_success("stack", 1550, dict(run, new_flag=1), str(path), defaults={"new_flag": 0}) is None
    # A newer machine's curve of the same recipe replaces the older one; the two are never averaged.
    later = [dict(r, commit="b", machine="CPU Y, 2 threads") for r in (dict(rec, budget_min=5, steps=1000, success=0.1),
                                                                       dict(rec, budget_min=10, steps=2000, success=0.3))]
    path.write_text(json.dumps([dict(r, commit="a") for r in curve] + later))
    y, machine = runtime.expected_success("stack", 1500, run, str(path))
    assert abs(y - 0.2) < 1e-9 and machine.startswith("CPU Y")
    # A later commit's budget on the same machine joins its curve (the default did not change).
    more = dict(rec, commit="c", machine="CPU Y, 2 threads", budget_min=20, steps=3000, success=0.5)
    path.write_text(json.dumps([dict(r, commit="a") for r in curve] + later + [more]))
    assert abs(runtime.expected_success("stack", 2500, run, str(path))[0] - 0.4) < 1e-9


def test_twin_losses_train_on_demos_with_twins_and_pairs_share_their_shifts(tmp_path):
    args = TINY + ["--plus-p", "1.0", "--consistency", "1.0", "--steps", "2", "--data", str(tmp_path)]
    T.main(args + ["--out", str(tmp_path / "o")])
    recs = [json.loads(ln) for ln in open(tmp_path / "o" / "stack_cac" / "log.jsonl")]
    assert recs[-1]["l_cons"] > 0                                   # perturbed views differ from their twins
    T.main([a if a != "1.0" or b != "--consistency" else "0" for b, a in zip([None] + args, args)]
           + ["--out", str(tmp_path / "off")])
    off = [json.loads(ln) for ln in open(tmp_path / "off" / "stack_cac" / "log.jsonl")]
    assert off[-1]["l_cons"] is None                                # weight 0: no twin pass, nothing logged
    a = T.parse_args(args)
    data, _ = demos.load_or_make_demos(a, print)
    assert demos.demo_cache(a)[0].endswith("_twins.npz") and len(data["twin_images"]) > 0
    policy, chunks, masks = T.build_policy(a, data, torch.device("cpu"))
    tw = demos.twins(data, policy)                     # plus_p 1: every frame has a twin image
    assert (tw["twin_of"] >= 0).all() and tw["twin_mask"].all()
    tw["twin_of"][:2] = -1                             # as a frame of an unperturbed scene would have
    tw["twin_mask"][5] = False                         # ... and one whose twin is itself, wording included
    i = torch.tensor([0, 1, 5, 6])
    tensors = {k: torch.zeros(len(data["images"]), 1) for k in ("actions", "action_mask", "z_oat", "objects")}
    tensors.update(images=torch.from_numpy(data["images"]), text=tw["twin_text"], state=torch.zeros(len(data["images"]), 1),
                   **tw)
    b = T.get_batch(tensors, i, torch.Generator().manual_seed(3), torch.device("cpu"))
    assert b["twin_rows"].tolist() == [0, 1, 3]                                    # frame 5 has no twin pass
    assert torch.equal(b["twin_images"][:2], b["images"][:2])                      # its own twin: the same shift
    assert not torch.equal(b["twin_images"][2], b["images"][3])
    assert torch.equal(b["twin_text"], tw["twin_text"][[0, 1, 6]])
    plain = T.get_batch({k: v for k, v in tensors.items() if not k.startswith("twin")}, i,
                        torch.Generator().manual_seed(3), torch.device("cpu"))
    assert torch.equal(plain["images"], b["images"])                               # the batch RNG stream is unchanged
    with pytest.raises(SystemExit):
        T.parse_args(TINY + ["--consistency", "1.0", "--variant", "baseline"])


def test_a_run_without_twins_reads_the_same_demos_from_the_twins_file(tmp_path):
    with_twins = T.parse_args(TINY + ["--plus-p", "1.0", "--consistency", "1.0", "--data", str(tmp_path)])
    without = T.parse_args(TINY + ["--plus-p", "1.0", "--variant", "baseline", "--data", str(tmp_path)])
    data, key = demos.load_or_make_demos(with_twins, print)
    assert len(data["twin_images"]) > 0
    said = []
    plain, plain_key = demos.load_or_make_demos(without, said.append)
    assert plain_key == key and "without its twins" in said[0]
    assert not os.path.exists(demos.demo_cache(without)[0])                 # nothing rendered or written again
    assert set(plain) == set(data) - set(demos.TWIN_KEYS)
    # What makes this valid: rendering the twins leaves the demos as the expert makes them without.
    fresh = demos.generate_demos("stack", demos.demo_seeds("stack", 0, 2), "plus", plus_p=1.0)
    assert set(fresh) == set(plain) and all(np.array_equal(fresh[k], plain[k]) for k in fresh)


def test_a_second_run_over_a_finished_one_is_refused_before_anything_is_written(data_dir, tmp_path):
    """README's command typed twice must not truncate the first run's log or overwrite its checkpoint."""
    out = tmp_path / "o"
    argv = ["train.py", *TINY, "--steps", "3", "--data", str(data_dir), "--out", str(out)]
    assert run_cli(*argv).returncode == 0
    run = out / "stack_cac"
    log, ck = (run / "log.jsonl").read_bytes(), (run / "ckpt.pt").read_bytes()
    r = run_cli(*argv)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and all(w in lines[0] for w in ("--resume", "--overwrite", "--out"))
    assert (run / "log.jsonl").read_bytes() == log and (run / "ckpt.pt").read_bytes() == ck      # nothing lost
    r = run_cli(*argv, "--resume", "--overwrite")
    assert r.returncode == 2 and "choose one" in r.stderr and (run / "ckpt.pt").read_bytes() == ck
    r = run_cli(*[a if a != "3" else "2" for a in argv], "--overwrite")                 # start over, on purpose
    assert r.returncode == 0 and torch.load(run / "ckpt.pt", weights_only=True)["step"] == 2
    assert [json.loads(ln)["step"] for ln in open(run / "log.jsonl")] == [2]             # the new run's log alone


def test_resume_on_a_damaged_checkpoint_is_one_line_and_exit_2(data_dir, tmp_path):
    out = tmp_path / "o"
    argv = ["train.py", *TINY, "--steps", "3", "--data", str(data_dir), "--out", str(out)]
    assert run_cli(*argv).returncode == 0
    ck = out / "stack_cac" / "ckpt.pt"
    ck.write_bytes(ck.read_bytes()[:2000])                                               # a torn file
    for extra in ((), ("--minutes", "5")):                  # --minutes reads the checkpoint's steps first
        r = run_cli(*argv, "--resume", *extra)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "damaged" in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert len(ck.read_bytes()) == 2000                                                  # left as it was


def test_a_damaged_demo_or_tokenizer_cache_is_rebuilt_and_said(tmp_path):
    data = tmp_path / "d"
    argv = ["train.py", *TINY, "--steps", "1", "--data", str(data)]
    assert run_cli(*argv, "--out", str(tmp_path / "a")).returncode == 0
    demo, = data.glob("demos_*.npz")
    oat, = data.glob("oat_*.pt")
    demo.write_bytes(demo.read_bytes()[:5000])                             # torn, as by a killed save
    oat.write_bytes(b"not a tokenizer")
    r = run_cli(*argv, "--out", str(tmp_path / "b"))
    assert r.returncode == 0 and "unreadable" in r.stdout and "rebuilding" in r.stdout and "retraining" in r.stdout
    w0, w1 = (_weights(tmp_path / d / "stack_cac" / "ckpt.pt") for d in "ab")
    assert all(torch.equal(w0[k], w1[k]) for k in w0)                    # rebuilt as they were: the same run


def test_the_ema_ramps_up_to_its_cap():
    """The EMA that checkpoints keep: decay min(EMA, (1 + step) / (10 + step)), so the first steps
    are not averaged with the random init (step 0: decay 0.1) and late ones average ~1000 steps."""
    args = T.parse_args(TINY)
    torch.manual_seed(0)
    policy = CACPolicy(T.PolicyConfig(vlm=T.VLMConfig(width=32, heads=2, layers=1, vocab=("stack",))))
    trainer = T.Trainer(policy, args, "stack", 0, 1, "unused.pt")
    for step, decay in ((0, 0.1), (90, 0.91), (10**6, T.EMA)):
        old = [p.clone() for p in trainer.ema.parameters()]
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(1.0)
        trainer.step = step
        trainer.update_ema()
        for e, o, p in zip(trainer.ema.parameters(), old, policy.parameters()):
            assert torch.allclose(e, decay * o + (1 - decay) * p, atol=1e-5)


def test_a_diverged_step_stops_with_one_line_before_the_optimiser_takes_it(monkeypatch, capsys):
    """A non-finite gradient (here from step 3 on) ends training with exit 2 before opt.step, so
    neither the weights nor a checkpoint ever hold it."""
    args = T.parse_args(TINY + ["--steps", "10"])
    torch.manual_seed(0)
    policy = CACPolicy(T.PolicyConfig(vlm=T.VLMConfig(width=32, heads=2, layers=1, vocab=("stack",))))
    trainer = T.Trainer(policy, args, "stack", 0, 1, "unused.pt")
    stepped = []
    monkeypatch.setattr(trainer.opt, "step", lambda *a, **k: stepped.append(1))
    monkeypatch.setattr(T, "get_batch", lambda *a, **k: None)
    scale = lambda: float("inf") if trainer.step >= 2 else 1.0

    def model(batch):
        loss = sum(p.sum() for p in policy.parameters()) * scale() * 1e-9
        return {k: None for k in ("l_act", "l_align", "l_ground", "l_cons")} | {"gate": torch.zeros(1)}, loss
    with pytest.raises(SystemExit) as e:
        T.train_loop(trainer, model, {"images": torch.zeros(4)}, args, None, print)
    assert e.value.code == 2 and len(stepped) == 2 and trainer.step == 2
    assert "the loss is inf, the gradient norm inf, at step 3" in capsys.readouterr().err


def test_a_policy_in_the_fields_format_round_trips_and_bad_files_are_one_line(data_dir, tmp_path):
    """train.py writes the EMA policy as config.json + model.safetensors beside ckpt.pt; loaded back
    it gives the very actions of the torch checkpoint, and eval.py reads it like one."""
    out = tmp_path / "o"
    T.main(TINY + ["--steps", "3", "--data", str(data_dir), "--out", str(out)])
    folder = out / "stack_cac" / "policy"
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    a, ck_a = load_policy(str(out / "stack_cac" / "ckpt.pt"))
    b, ck_b = load_policy(str(folder))
    assert ck_b["step"] == ck_a["step"] == 3 and ck_b["meta"]["run"] == ck_a["meta"]["run"]
    env = E.sim_ur7e.UR7eEnv("stack")
    obs = a.obs_to_batch([env.reset(seed=E.TEST_SEED0)[0]])
    env.close()
    noise = torch.randn(1, 10, 5)
    assert torch.equal(a.predict_action_chunk(obs, noise=noise), b.predict_action_chunk(obs, noise=noise))
    assert torch.equal(b.normalizer.low, a.normalizer.low) and torch.equal(b.normalizer.high, a.normalizer.high)
    r = run_cli("eval.py", "--checkpoint", str(folder), "--episodes", "1", "--out", str(tmp_path / "e"))
    assert r.returncode == 0 and json.load(open(tmp_path / "e" / "eval_clean.json"))[0]["step"] == 3
    weights = (folder / "model.safetensors").read_bytes()
    config = (folder / "config.json").read_text()
    other = CACPolicy(dataclasses.replace(b.cfg, vlm=dataclasses.replace(b.cfg.vlm, width=16, heads=2)))
    other.save_pretrained(str(tmp_path / "w16"))
    for damage, says in ((lambda: (folder / "model.safetensors").write_bytes(weights[:3000]), "damaged"),
                         (lambda: (folder / "model.safetensors").write_bytes((tmp_path / "w16" / "model.safetensors")
                                                                            .read_bytes()), "does not fit"),
                         (lambda: (folder / "config.json").write_text(config.replace('"width"', '"breadth"')),
                          "not a config"),
                         (lambda: (folder / "model.safetensors").unlink(), "missing")):
        (folder / "model.safetensors").write_bytes(weights)
        (folder / "config.json").write_text(config)
        damage()
        r = run_cli("eval.py", "--checkpoint", str(folder), "--episodes", "1", "--out", str(tmp_path / "e"))
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and says in lines[0] and "Traceback" not in r.stderr, r.stderr

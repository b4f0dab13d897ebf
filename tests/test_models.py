"""Model components: masks (by gradients), gate, FSQ, nested dropout, flow matching, learning."""
import dataclasses
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cac_gate import CACConfig, CACLayer, LatentProjector
from checkpoint import config_from_json
from expert import VARIANTS, CACPolicy, PolicyConfig, align_loss, consistency_loss, euler_sample, sample_time
from oat import OAT, Normalizer, OATConfig, fsq_ids, fsq_quantize
from oracles import uncached_chunk
from vlm import VLM, VLMConfig

VOCAB = ("stack", "the", "red", "blue", "block", "on")


def tiny_vlm(**kw):
    return VLMConfig(width=32, heads=2, vit_layers=1, layers=2, max_text=8, vocab=VOCAB, **kw)


def tiny_batch(B=4, with_z=True):
    g = torch.Generator().manual_seed(0)
    b = {"images": torch.randint(0, 256, (B, 2, 64, 64, 3), dtype=torch.uint8, generator=g),
         "text": VLM(tiny_vlm()).tokenizer(["stack the red block on the blue block", "stack the blue block"] * (B // 2)),
         "state": torch.rand(B, 1, generator=g), "actions": torch.rand(B, 10, 5, generator=g) * 2 - 1,
         "action_mask": torch.ones(B, 10), "origin": torch.rand(B, 4, generator=g)}
    if with_z:
        b["z_oat"] = torch.rand(B, 8, 4, generator=g) * 2 - 1
    return b


def tiny_policy(variant="cac"):
    torch.manual_seed(0)
    p = CACPolicy(PolicyConfig(variant=variant, vlm=tiny_vlm()))
    p.normalizer.fit(torch.rand(50, 5) * 2 - 1)
    return p


def test_prefix_never_reads_the_queries():
    vlm = VLM(tiny_vlm())
    b = tiny_batch()
    out = vlm(b["images"], b["text"], b["state"])
    sum(k.sum() + v.sum() for k, v in out["prefix_kv"]).backward()
    assert vlm.queries.grad is None or vlm.queries.grad.abs().max() == 0
    assert vlm.stem.convs[0].weight.grad.abs().max() > 0                        # the check itself can fail


def test_unused_pad_columns_are_dropped_without_changing_the_outputs():
    # An instruction's outputs must not depend on how long the others in its batch are: alone,
    # its pad columns are dropped; beside an 8-word one, none are.
    torch.manual_seed(0)
    vlm = VLM(tiny_vlm()).eval()
    img, state = tiny_batch(2)["images"], torch.rand(2, 1)
    alone = vlm.tokenizer(["stack the red block", "stack the blue block"])
    beside = vlm.tokenizer(["stack the red block", "stack the red block on the blue block"])
    with torch.no_grad():
        a = vlm(img, alone, state)
        b = vlm(img, beside, state)
    assert a["prefix_valid"].shape[1] + 4 == b["prefix_valid"].shape[1]
    for key in ("z_hat", "summary", "ground"):
        assert torch.allclose(a[key][0], b[key][0], atol=1e-5), key


def test_film_conditions_the_stem_on_word_order():
    torch.manual_seed(0)
    vlm = VLM(tiny_vlm())
    img = tiny_batch(B=2)["images"][:1].expand(2, -1, -1, -1, -1)          # one image, two instructions
    text = vlm.tokenizer(["stack the red block on the blue block", "stack the blue block on the red block"])
    same = vlm.embed_images(img, text)
    assert torch.equal(same[0], same[1])                                 # zero init: FiLM starts as identity
    same.sum().backward()
    assert all(f.weight.grad.abs().max() > 0 for f in vlm.stem.film)          # ...and still learns
    with torch.no_grad():
        for f in vlm.stem.film:
            f.weight.normal_(0, 0.1)
    tok = vlm.embed_images(img, text)                                    # same words, other order
    assert (tok[0] - tok[1]).abs().max() > 1e-3


def test_channel_image_norm_ignores_a_per_channel_light_gain():
    # A brighter, dimmer or tinted light scales each colour channel (below saturation): the
    # "channel" input scaling must hand the stem the same image; "fixed" must not.
    g = torch.Generator().manual_seed(0)
    img = torch.randint(20, 100, (1, 2, 64, 64, 3), generator=g).float()
    lit = (img * torch.tensor([1.8, 0.7, 1.3])).round().to(torch.uint8)
    img = img.to(torch.uint8)
    text = VLM(tiny_vlm()).tokenizer(["stack the red block"])
    for norm, same in (("channel", True), ("fixed", False)):
        torch.manual_seed(0)
        vlm = VLM(tiny_vlm(image_norm=norm))
        with torch.no_grad():
            a, b = vlm.embed_images(img, text), vlm.embed_images(lit, text)
        assert ((a - b).abs().max() < 0.04) == same, norm        # 0.014 (uint8 rounding) vs 0.13 here
    with pytest.raises(ValueError, match="image_norm"):
        VLM(tiny_vlm(image_norm="per_pixel"))


def test_queries_reach_the_expert_only_through_z_hat():
    p = tiny_policy()
    b = tiny_batch()
    out = p.vlm(b["images"], b["text"], b["state"])
    z = out["z_hat"].detach().requires_grad_(True)                       # cut the z_hat path
    v, _ = p.expert(b["actions"], torch.full((4,), 0.5), out, p.memory(z))
    v.sum().backward()
    assert p.vlm.queries.grad is None or p.vlm.queries.grad.abs().max() == 0
    assert z.grad.abs().max() > 0                                         # ...but z_hat itself does matter
    p.zero_grad()
    out = p.vlm(b["images"], b["text"], b["state"])
    v, _ = p.expert(b["actions"], torch.full((4,), 0.5), out, p.memory(out["z_hat"]))
    v.sum().backward()
    assert p.vlm.queries.grad.abs().max() > 0


def test_self_memory_feeds_the_expert_z_hat_instead_of_z_oat():
    b = tiny_batch()
    for frac, reads_z_oat in ((0.0, True), (1.0, False)):
        torch.manual_seed(0)
        p = CACPolicy(PolicyConfig(vlm=tiny_vlm(), mem_self_frac=frac, align_weight=0.0))
        p.normalizer.fit(torch.rand(50, 5) * 2 - 1)
        z = b["z_oat"].clone().requires_grad_(True)
        p({**b, "z_oat": z})[1].backward()
        assert bool(z.grad.abs().max() > 0) == reads_z_oat


@pytest.mark.parametrize("variant", ["cac", "no_gate", "no_latent", "baseline"])
def test_mode_none_ignores_z_inside_the_cac_layers(variant):
    """Hand the expert conditioning tokens c = phi_c(z) directly (policy.memory would give None
    in mode 'none'): the CAC layers of 'none' must ignore them, the others must not."""
    p = tiny_policy(variant)
    with torch.no_grad():
        for layer in p.expert.layers:                          # open the gate and the update path
            layer.cac.w_g.bias.fill_(0.0)
    b = tiny_batch()
    out = p.vlm(b["images"], b["text"], b["state"])
    z = torch.rand(4, 8, 4, requires_grad=True)
    t = torch.full((4,), 0.5)
    v, stats = p.expert(b["actions"], t, out, p.phi_c(z))
    v.sum().backward()
    ignored = z.grad is None or z.grad.abs().max() == 0
    assert ignored == (VARIANTS[variant][0] == "none")
    if ignored:
        assert torch.equal(v, p.expert(b["actions"], t, out, None)[0]) and all(s["gate"].max() == 0 for s in stats)


def test_the_loss_is_eq_12_plus_the_two_named_deviation_terms(monkeypatch):
    """L = L_act + lambda_align L_align + w_ground L_ground + w_cons L_cons, each term computed
    here from the step's own draws, and a term that is off adds nothing."""
    import expert
    b = tiny_batch()
    rows = torch.tensor([1, 3])
    twin = {"twin_images": torch.flip(b["images"], [3])[rows], "twin_text": b["text"][rows], "twin_rows": rows}
    b = {**b, **twin, "objects": torch.rand(4, tiny_vlm().ground_dim)}
    torch.manual_seed(0)
    p = CACPolicy(PolicyConfig(vlm=tiny_vlm(), align_weight=0.3, ground_weight=0.7, consistency_weight=2.0,
                               mem_self_frac=0.0, mem_noise_frac=0.0))
    p.normalizer.fit(torch.rand(50, 5) * 2 - 1)
    monkeypatch.setattr(expert, "sample_time", lambda n, device=None: torch.full((n,), 0.4))
    seen, forward = {}, p.expert.forward
    p.expert.forward = lambda x_t, t, *a: seen.setdefault("v", (seen.update(x_t=x_t), forward(x_t, t, *a))[1])
    info, loss = p(b)
    v, eps = seen["v"][0], (seen["x_t"] - 0.6 * b["actions"]) / 0.4
    out = p.vlm(b["images"], b["text"], b["state"])
    twin_z = p.vlm(twin["twin_images"], twin["twin_text"], b["state"][rows])["z_hat"]
    l_act = F.mse_loss(v, eps - b["actions"])
    l_align = F.smooth_l1_loss(out["z_hat"], b["z_oat"])
    l_ground = F.smooth_l1_loss(out["ground"], b["objects"])
    l_cons = F.smooth_l1_loss(out["z_hat"][rows], twin_z)
    assert torch.allclose(info["l_act"], l_act, atol=1e-5) and torch.allclose(info["l_cons"], l_cons, atol=1e-6)
    assert torch.allclose(loss, l_act + 0.3 * l_align + 0.7 * l_ground + 2.0 * l_cons, atol=1e-5)
    assert not torch.allclose(loss, l_act + 0.1 * l_align + 0.7 * l_ground + 2.0 * l_cons, atol=1e-4)  # weights count
    # The baseline has no latent path: no L_align, no consistency; the loss is L_act + L_ground.
    torch.manual_seed(0)
    base = CACPolicy(PolicyConfig(variant="baseline", vlm=tiny_vlm(), consistency_weight=2.0))
    info, loss = base({k: v for k, v in b.items() if k != "objects"})
    assert info["l_align"] is None and info["l_cons"] is None and info["l_ground"] is None
    assert torch.equal(loss, info["l_act"])


def test_a_padded_action_step_gives_no_l_act_and_no_gradient():
    """Past an episode's end the chunk is padded (demos.make_chunks) and masked: whatever the
    expert predicts there costs nothing and teaches nothing."""
    p, b = tiny_policy(), tiny_batch()
    b["action_mask"][:, 6:] = 0                                             # the last 4 steps are padding
    kept, forward = {}, p.expert.forward

    def keep_v(x_t, t, *a):
        v, stats = forward(x_t, t, *a)
        v.retain_grad()
        kept.update(v=v, x_t=x_t, t=t[:, None, None])
        return v, stats
    p.expert.forward = keep_v
    info, loss = p(b)
    loss.backward()
    v, g, a = kept["v"], kept["v"].grad, b["actions"]
    assert g[:, 6:].abs().max() == 0 and g[:, :6].abs().min() > 0
    eps = (kept["x_t"] - (1 - kept["t"]) * a) / kept["t"]
    real = ((v - (eps - a)) ** 2)[:, :6].mean()
    assert torch.allclose(info["l_act"], real, atol=1e-5)
    assert not torch.allclose(info["l_act"], ((v - (eps - a)) ** 2).mean(), atol=1e-4)   # padding would count


def test_a_config_from_other_code_is_refused_not_filled_with_defaults():
    from dataclasses import asdict
    d = {"policy": asdict(PolicyConfig(vlm=tiny_vlm()))}
    assert config_from_json(json.dumps(d)) == PolicyConfig(vlm=tiny_vlm())       # the round trip
    del d["policy"]["vlm"]["mlp_ratio"]                                            # a config from before the field
    with pytest.raises(ValueError, match="missing.*mlp_ratio"):
        config_from_json(json.dumps(d))
    d = {"policy": {**asdict(PolicyConfig(vlm=tiny_vlm())), "flow_samples": 1}}    # a field this code dropped
    with pytest.raises(ValueError, match="unknown.*flow_samples"):
        config_from_json(json.dumps(d))
    # A lever that left the code: a checkpoint made with it off is this code's model, one made with it on is not.
    old = asdict(PolicyConfig(vlm=tiny_vlm()))
    old.update(align_twin=False, summary_consistency_weight=0.0, vlm={**old["vlm"], "spread": False, "word_pieces": 0})
    assert config_from_json(json.dumps({"policy": old})) == PolicyConfig(vlm=tiny_vlm())
    old["vlm"]["word_pieces"] = 3
    with pytest.raises(ValueError, match="word_pieces"):
        config_from_json(json.dumps({"policy": old}))
    old["vlm"].update(word_pieces=0, global_norm=True)       # stage one's rejected global-token norm, on
    with pytest.raises(ValueError, match="global_norm"):
        config_from_json(json.dumps({"policy": old}))
    old["vlm"].update(global_norm=False, foresight=0)       # chains' rejected foresight head: off reads, on does not
    old["foresight_weight"] = 0.0
    assert config_from_json(json.dumps({"policy": old})) == PolicyConfig(vlm=tiny_vlm())
    old.update(foresight_weight=0.5, vlm={**old["vlm"], "foresight": 8})
    with pytest.raises(ValueError, match="foresight"):
        config_from_json(json.dumps({"policy": old}))


def test_policy_does_not_change_the_callers_config():
    cfg = PolicyConfig(variant="baseline", vlm=tiny_vlm(), state_indices=(4, 5))
    p = CACPolicy(cfg)
    assert cfg.vlm.n_queries == 8 and cfg.vlm.state_dim == 1                      # untouched
    assert p.cfg.vlm.n_queries == 0 and p.cfg.vlm.state_dim == 2                  # the resolved copy
    assert CACPolicy(PolicyConfig(vlm=cfg.vlm)).cfg.vlm.n_queries == 8            # a later policy is not a baseline


def test_gate_starts_closed_and_ungated_is_x_plus_independent_cross_attention():
    cfg = CACConfig(width=32, heads=2)
    layer, phi = CACLayer(cfg), LatentProjector(cfg)
    x, c = torch.randn(3, 10, 32), phi(torch.rand(3, 8, 4))
    _, stats = layer(x, layer.memory_kv(c))
    assert torch.allclose(stats["gate"], torch.sigmoid(torch.tensor(-5.0)).expand(3), atol=1e-6)
    ung = CACLayer(CACConfig(width=32, heads=2, mode="ungated"))
    ung.load_state_dict(layer.state_dict())
    # The reference: torch's own multi-head attention with the layer's weights copied in.
    mha = torch.nn.MultiheadAttention(32, 2, batch_first=True)
    with torch.no_grad():
        mha.in_proj_weight.copy_(torch.cat([ung.q.weight, ung.kv.weight]))
        mha.in_proj_bias.copy_(torch.cat([ung.q.bias, ung.kv.bias]))
        mha.out_proj.weight.copy_(ung.out.weight)
        mha.out_proj.bias.copy_(ung.out.bias)
    xn = F.layer_norm(x, (32,), ung.norm.weight, ung.norm.bias)
    out, _ = ung(x, ung.memory_kv(c))
    assert torch.allclose(out, x + mha(xn, c, c, need_weights=False)[0], atol=1e-5)
    gated, _ = layer(x, layer.memory_kv(c))
    assert not torch.allclose(gated, out, atol=1e-3)                        # the gate does scale it down
    off = CACLayer(CACConfig(width=32, heads=2, mode="none"))
    none, _ = off(x, off.memory_kv(c))
    assert torch.equal(none, x)
    with pytest.raises(ValueError, match="gated"):
        CACLayer(CACConfig(mode="loud"))


def test_oat_registers_are_causal_and_read_every_action_step():
    """Register i may read registers <= i and all action steps, never a later register: that
    one-way mask is what orders the tokens coarse to fine (gradients show what each reads)."""
    torch.manual_seed(0)
    oat = OAT(OATConfig(width=32, heads=2))
    actions = torch.randn(2, 10, 5, requires_grad=True)
    z = oat.encode(actions)
    for i in (0, 3, 7):
        oat.registers.grad, actions.grad = None, None
        z[:, i].sum().backward(retain_graph=True)
        reads = oat.registers.grad.abs().sum(1) > 0                          # (K,)
        assert reads.tolist() == [j <= i for j in range(8)], (i, reads)
        assert (actions.grad.abs().sum((0, 2)) > 0).all()                   # every action step


def test_vlm_queries_are_causal_among_themselves():
    torch.manual_seed(0)
    vlm = VLM(tiny_vlm())
    b = tiny_batch()
    z = vlm(b["images"], b["text"], b["state"])["z_hat"]
    for i in (0, 4, 7):
        vlm.queries.grad = None
        z[:, i].sum().backward(retain_graph=True)
        assert (vlm.queries.grad.abs().sum(1) > 0).tolist() == [j <= i for j in range(8)], i


def test_relative_actions_round_trip():
    p = tiny_policy()
    state = torch.rand(6, 11)
    chunk = torch.rand(6, 10, 5)
    origin = p.origin(state)
    assert torch.equal(origin, state[:, :4])
    rel = p.to_relative(chunk, origin)
    assert torch.allclose(rel[..., :4], chunk[..., :4] - state[:, None, :4]) and torch.equal(rel[..., 4], chunk[..., 4])
    assert torch.allclose(p.to_absolute(rel, origin), chunk, atol=1e-6)


def test_select_action_replans_every_n_action_steps_from_a_fresh_chunk():
    """select_action executes the first n_action_steps of each chunk, in order, then predicts a
    new chunk (ACT / LeRobot's action queue); reset() drops what is left of a chunk."""
    p = tiny_policy().eval()
    p.cfg = dataclasses.replace(p.cfg, n_action_steps=3)
    b = tiny_batch()
    obs = [{"images": b["images"][i].numpy(), "state": torch.rand(11).numpy(), "instruction": "stack the red block"}
           for i in range(2)]
    chunks, predict = [], p.predict_action_chunk
    p.predict_action_chunk = lambda batch: chunks.append(predict(batch)) or chunks[-1]
    p.reset()
    acts = [p.select_action(obs) for _ in range(4)]
    assert len(chunks) == 2 and all(a.shape == (2, 5) for a in acts)                # replanned after 3 actions
    assert all(np.array_equal(acts[i], chunks[0][:, i].numpy()) for i in range(3))
    assert np.array_equal(acts[3], chunks[1][:, 0].numpy())
    p.reset()
    p.select_action(obs)
    assert len(chunks) == 3                                                          # reset: a new chunk at once


def test_cached_sampling_equals_recomputing_everything():
    """The sampler's precomputed prefix K/V, adaLN modulation of every Euler time and CAC
    memory K/V must give exactly what recomputing them at each step gives (tests/oracles.py)."""
    p = tiny_policy()
    with torch.no_grad():
        for prm in p.parameters():            # open the zero-initialised gate and adaLN paths
            prm.add_(torch.randn_like(prm) * 0.1)
    p.eval()
    b = tiny_batch()
    noise, other = torch.randn(4, 10, 5), torch.randn(4, 10, 5)
    fast = p.predict_action_chunk(b, noise=noise)
    assert torch.allclose(fast, uncached_chunk(p, b, noise), atol=1e-5)
    assert not torch.allclose(fast, p.predict_action_chunk(b, noise=other), atol=1e-3)   # the comparison can fail


@pytest.mark.slow
def test_compiled_sampler_matches_eager():
    p = tiny_policy().eval()
    b = tiny_batch()
    noise = torch.randn(4, 10, 5)
    eager = p.predict_action_chunk(b, noise=noise)
    compiled = p.compile_sampler().predict_action_chunk(b, noise=noise)
    assert torch.allclose(eager, compiled, atol=1e-4)


def test_fsq_codes_lie_on_the_grid_and_ids_are_unique():
    levels = (8, 5, 5, 5)
    z = fsq_quantize(torch.randn(1000, 4) * 3, levels)
    for d, L in enumerate(levels):
        scaled = z[:, d] * (L // 2)
        assert torch.allclose(scaled, scaled.round(), atol=1e-5)
        assert scaled.min() >= -(L // 2) and scaled.max() <= (L - 1) // 2
    ids = fsq_ids(z, levels)
    assert ids.min() >= 0 and ids.max() < 1000
    assert len(set(ids.tolist())) == len({tuple(r) for r in z.tolist()})


def test_nested_dropout_decoding_ignores_tokens_beyond_k():
    oat = OAT(OATConfig(width=32))
    torch.nn.init.normal_(oat.dec_head[1].weight)                        # zero-init head would hide it
    z = fsq_quantize(torch.randn(2, 8, 4), oat.cfg.levels)
    z2 = z.clone()
    z2[:, 2:] = fsq_quantize(torch.randn(2, 6, 4), oat.cfg.levels)
    assert torch.allclose(oat.decode(z, 2), oat.decode(z2, 2))
    assert not torch.allclose(oat.decode(z, 8), oat.decode(z2, 8))


def test_normalizer_round_trip_and_errors():
    n = Normalizer(3)
    with pytest.raises(RuntimeError, match="no statistics"):
        n.normalize(torch.zeros(1, 3))
    a = torch.randn(100, 3)
    n.fit(a)
    x = n.normalize(a)
    assert x.min() >= -1 - 1e-6 and x.max() <= 1 + 1e-6
    assert torch.allclose(n.unnormalize(x), a, atol=1e-5)
    with pytest.raises(ValueError, match="constant"):
        Normalizer(2).fit(torch.stack([torch.randn(10), torch.ones(10)], 1))


def test_quantile_normalizer_scales_the_bulk_and_still_round_trips():
    a = torch.randn(10_000, 2)
    a[:50, 0] = 40.0                                     # rare outliers must not squash the bulk
    x = Normalizer(2, quantile=0.01).fit(a).normalize(a)
    assert (x[50:, 0].abs() < 1.5).float().mean() > 0.97 and x[:50, 0].min() > 10
    assert torch.allclose(Normalizer(2, quantile=0.01).fit(a).unnormalize(x), a, atol=1e-4)
    assert Normalizer(2).fit(a).normalize(a)[50:, 0].std() < 0.1 < 0.3 < x[50:, 0].std()   # min/max squashes the bulk


def test_oat_loss_weight_is_inverse_variance_and_enters_the_loss():
    torch.manual_seed(0)
    oat = OAT(OATConfig(width=32, heads=2, dec_layers=2))
    x = torch.randn(64, 10, 5) * torch.tensor([1.0, 0.1, 0.1, 0.1, 0.1])   # like ours: gripper dwarfs x, y, z, yaw
    oat.set_loss_weight(x, torch.ones(64, 10, dtype=torch.bool))
    w = oat.loss_weight
    assert abs(w.mean().item() - 1) < 1e-5 and 70 < (w[1:] / w[0]).min() and (w[1:] / w[0]).max() < 140
    torch.manual_seed(1)
    recon, loss = oat(x)
    assert torch.allclose(loss, ((recon - x) ** 2 * w).mean(), rtol=1e-5)
    assert "loss_weight" in oat.state_dict()                       # a cached tokenizer keeps its weights


def test_euler_with_exact_velocity_recovers_the_target():
    a = torch.randn(3, 10, 5)
    x = euler_sample(lambda x, t: (x - a) / t[:, None, None], torch.randn(3, 10, 5), steps=10)
    assert torch.allclose(x, a, atol=1e-5)


def test_time_sampler_matches_beta_moments():
    torch.manual_seed(0)
    t = sample_time(200_000)
    mean, var = 1.5 / 2.5, 1.5 / (2.5 ** 2 * 3.5)
    assert abs(t.mean() - (mean * 0.999 + 0.001)) < 3e-3 and abs(t.var() - var * 0.999 ** 2) < 3e-3
    assert t.min() >= 0.001 and t.max() <= 1.0


def test_oat_is_anytime_on_held_out_chunks():
    torch.manual_seed(0)
    oat = OAT(OATConfig(width=32, heads=2, dec_layers=2))
    tt = torch.linspace(0, 1, 10)[None, :, None]

    def chunks(n):
        c = torch.randn(n, 3, 5)
        return (c[:, :1] + c[:, 1:2] * tt + c[:, 2:] * tt ** 2).clamp(-3, 3)
    oat.normalizer.fit(chunks(2000).reshape(-1, 5))
    opt = torch.optim.AdamW(oat.parameters(), 3e-3)
    first = None
    for _ in range(300):
        _, loss = oat(oat.normalizer.normalize(chunks(64)))
        first = first or loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    held = oat.normalizer.normalize(chunks(1000))
    with torch.no_grad():
        z = oat.encode(held)
        errs = [F.mse_loss(oat.decode(z, k), held).item() for k in (1, 2, 4, 8)]
    assert errs[0] > errs[1] > errs[2] > errs[3], errs
    assert errs[3] < 0.7 * first


def test_each_model_overfits_one_batch():
    b = tiny_batch()
    vlm = VLM(tiny_vlm())
    oat = OAT(OATConfig(width=32, heads=2))
    oat.normalizer.fit(b["actions"].reshape(-1, 5))
    p = tiny_policy()
    losses = {}
    for name, model, fn in (("vlm", vlm, lambda: align_loss(vlm(b["images"], b["text"], b["state"])["z_hat"], b["z_oat"])),
                            ("oat", oat, lambda: oat(b["actions"])[1]), ("policy", p, lambda: p(b)[1])):
        opt = torch.optim.Adam(model.parameters(), 2e-3)
        for i in range(150):
            torch.manual_seed(i % 2)            # the same noise draws each time: a fixed regression
            loss = fn()
            losses.setdefault(name, loss.item())
            opt.zero_grad()
            loss.backward()
            opt.step()
        assert loss.item() < losses[name] / 10, (name, losses[name], loss.item())


def test_tokenizer_handles_unseen_words():
    tok = VLM(tiny_vlm()).tokenizer
    ids = tok(["Stack the PURPLE block!", ""])
    assert ids.shape == (2, 8) and ids[0, 2] == 1 and ids[1].sum() == 0


def test_grounding_loss_only_with_targets_and_weight():
    b = tiny_batch()
    objects = torch.rand(4, tiny_vlm().ground_dim)
    for weight, given, expect in ((1.0, True, True), (1.0, False, False), (0.0, True, False)):
        torch.manual_seed(0)
        p = CACPolicy(PolicyConfig(vlm=tiny_vlm(), ground_weight=weight))
        p.normalizer.fit(torch.rand(50, 5) * 2 - 1)
        info, loss = p({**b, "objects": objects} if given else b)
        assert (info["l_ground"] is not None) == expect
        loss.backward()
        assert bool(p.vlm.ground[1].weight.grad is not None and p.vlm.ground[1].weight.grad.abs().max() > 0) == expect


def test_align_loss_mask_gives_masked_tokens_no_loss_and_no_gradient():
    """CAC-VLA Eq. 6: L_align = sum_i m_i SmoothL1(z_hat_i, z_i) / sum_i m_i."""
    z_hat, z = torch.randn(3, 8, 4, requires_grad=True), torch.randn(3, 8, 4)
    m = torch.zeros(3, 8)
    m[:, :4] = 1                                                            # the first 4 tokens count
    loss = align_loss(z_hat, z, m)
    loss.backward()
    assert torch.allclose(loss, F.smooth_l1_loss(z_hat[:, :4], z[:, :4], beta=1.0))
    assert z_hat.grad[:, 4:].abs().max() == 0 and z_hat.grad[:, :4].abs().min() > 0
    moved = z_hat.detach().clone()
    moved[:, 4:] += 10.0                                                    # masked tokens: anything goes
    assert torch.allclose(align_loss(moved, z, m), loss)


def test_gate_is_one_value_per_sample_shared_by_the_action_tokens_and_reads_x():
    """CAC-VLA Eq. 10: g = sigmoid(W_g tanh(W_x AvgPool(Norm(x)))) has shape (B, 1, D)."""
    torch.manual_seed(0)
    layer, phi = CACLayer(CACConfig(width=32, heads=2)), LatentProjector(CACConfig(width=32, heads=2))
    torch.nn.init.normal_(layer.w_g.weight, std=0.5)                        # a trained, open gate
    x, kv = torch.randn(2, 10, 32), layer.memory_kv(phi(torch.rand(2, 8, 4)))
    out, _ = layer(x, kv)
    xn = layer.norm(x)
    g, u = layer.gate(xn), layer.cross_attn(xn, kv)
    assert g.shape == (2, 1, 32)
    assert torch.allclose(out - x, g * u, atol=1e-6)                        # every token gets the same g
    assert torch.allclose(layer.gate(layer.norm(x[:, torch.randperm(10)])), g, atol=1e-6)   # pooled: order-free
    assert (layer.gate(layer.norm(2 * x + 1 + torch.randn(2, 10, 32))) - g).abs().max() > 1e-3  # other x, other g
    assert (g[0] - g[1]).abs().max() > 1e-3                                 # per sample


def test_flow_matching_regresses_eps_minus_a_at_a_known_time(monkeypatch):
    """openpi's convention: x_t = t * eps + (1 - t) * a, target u = eps - a (t = 1 is noise)."""
    import expert
    p, b = tiny_policy(), tiny_batch()
    monkeypatch.setattr(expert, "sample_time", lambda n, device=None: torch.full((n,), 0.25))
    seen, forward = {}, p.expert.forward
    p.expert.forward = lambda x_t, t, *a, **kw: seen.setdefault("v", (seen.update(x_t=x_t, t=t), forward(x_t, t, *a, **kw))[1])
    info, _ = p(b)
    a, v = b["actions"], seen["v"][0]
    assert torch.equal(seen["t"], torch.full((4,), 0.25))
    eps = (seen["x_t"] - 0.75 * a) / 0.25                                   # the noise the step drew
    assert 0.7 < eps.std() < 1.3                                            # ... is a standard normal draw
    assert torch.allclose(info["l_act"], ((v - (eps - a)) ** 2).mean(), atol=1e-5)
    assert not torch.allclose(info["l_act"], ((v - (a - eps)) ** 2).mean(), atol=1e-3)


def test_consistency_loss_sends_no_gradient_into_the_twin_and_pulls_the_perturbed_view():
    z, z_twin = torch.randn(3, 8, 4, requires_grad=True), torch.randn(3, 8, 4, requires_grad=True)
    consistency_loss(z, z_twin).backward()
    assert z_twin.grad is None and z.grad.abs().min() > 0
    # In the policy: only the samples with a twin count, and the twin's VLM pass is a target only.
    b = tiny_batch()
    rows = torch.tensor([0, 2])
    twin = {"twin_images": torch.flip(b["images"], [3])[rows], "twin_text": b["text"].flip(0)[rows], "twin_rows": rows}
    torch.manual_seed(0)
    p = CACPolicy(PolicyConfig(vlm=tiny_vlm(), consistency_weight=1.0))
    out = p.vlm(b["images"], b["text"], b["state"])
    l_cons = p.consistency({**b, **twin}, out)
    twin_z = p.vlm(twin["twin_images"], twin["twin_text"], b["state"][rows])["z_hat"]
    assert torch.allclose(l_cons, consistency_loss(out["z_hat"][rows], twin_z))
    l_cons.backward()
    assert p.vlm.queries.grad.abs().max() > 0                                # it moves the perturbed view
    none = {"twin_rows": rows[:0], "twin_images": twin["twin_images"][:0], "twin_text": twin["twin_text"][:0]}
    assert p.consistency({**b, **none}, out) is None
    assert tiny_policy()({**b, **twin})[0]["l_cons"] is None                # off by default: no twin pass


def test_held_gate_passes_the_learned_gate_through_then_returns_its_per_step_mean_for_any_input():
    import os
    import sys
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
    from latent_closed_loop import HeldGate
    torch.manual_seed(0)
    layer = CACLayer(CACConfig(width=16, heads=2))
    torch.nn.init.normal_(layer.w_g.weight)                  # a gate that reads x
    learned, held = layer.gate, HeldGate(layer, steps=2)
    xs = [torch.randn(3, 5, 16) for _ in range(4)]           # two chunks of two Euler steps
    assert all(torch.equal(layer.gate(x), learned(x)) for x in xs)
    means = [torch.cat([learned(xs[i]), learned(xs[i + 2])]).mean((0, 1)) for i in (0, 1)]
    held.hold, held.calls = True, 0
    for step in (0, 1, 0):
        g = layer.gate(torch.randn(4, 5, 16))
        assert g.shape == (4, 1, 16) and torch.allclose(g, means[step].expand(4, 1, 16))
    x = torch.randn(2, 5, 16)
    kv = layer.memory_kv(torch.randn(2, 8, 16))
    held.calls = 1                                           # the forward pass uses the held step-1 gate
    assert torch.allclose(layer(x, kv)[0], x + means[1] * layer.cross_attn(layer.norm(x), kv))


def test_memory_noise_and_self_memory_touch_their_stated_fractions_of_the_samples():
    """Training memory (expert.training_memory): z_oat + N(0, 0.05^2) on mem_noise_frac of the
    samples (the authors' code), the VLM's own detached z_hat on mem_self_frac of them."""
    p = tiny_policy().train()
    B = 4000
    z_oat, z_hat = torch.rand(B, 8, 4) * 2 - 1, torch.full((B, 8, 4), 5.0, requires_grad=True)
    p.cfg = dataclasses.replace(p.cfg, mem_self_frac=0.0, mem_noise_frac=0.2, mem_noise_std=0.05)
    torch.manual_seed(0)
    d = p.training_memory(z_oat, z_hat) - z_oat
    noisy = d.flatten(1).abs().max(1).values > 0                    # a whole sample is noised, or none of it
    assert abs(noisy.float().mean() - 0.2) < 0.025 and (d[~noisy] == 0).all()
    assert abs(d[noisy].std() - 0.05) < 0.005
    p.cfg = dataclasses.replace(p.cfg, mem_self_frac=0.5, mem_noise_frac=0.0)
    z = p.training_memory(z_oat, z_hat)
    own = (z == 5.0).flatten(1).all(1)
    assert abs(own.float().mean() - 0.5) < 0.03 and torch.equal(z[~own], z_oat[~own]) and not z.requires_grad
    assert p.eval().training_memory(z_oat, z_hat) is z_oat                   # never at inference


def test_nested_dropout_draws_keep_from_its_choices_per_sample(monkeypatch):
    """OAT's ordering (nested dropout): each training sample decodes from a prefix of k tokens,
    k drawn uniformly from keep_choices = (1, 2, 4, 8)."""
    oat = OAT(OATConfig(width=32, heads=2))
    oat.normalizer.fit(torch.rand(50, 5) * 2 - 1)
    drawn, decode = [], oat.decode
    monkeypatch.setattr(oat, "decode", lambda z, keep=None: drawn.append(keep) or decode(z, keep))
    torch.manual_seed(0)
    oat(torch.rand(4000, 10, 5) * 2 - 1)
    keep = drawn[0]
    assert keep.shape == (4000,) and set(keep.tolist()) == {1, 2, 4, 8}
    counts = torch.bincount(keep)[[1, 2, 4, 8]].float() / 4000
    assert (counts - 0.25).abs().max() < 0.03


def test_the_experts_joint_attention_ignores_padded_prefix_tokens():
    """The expert reads [prefix K/V ; its own K/V] with the prefix's pad slots masked: whatever the
    VLM left in a pad slot's K/V cannot move the velocity."""
    p = tiny_policy()
    with torch.no_grad():
        for prm in p.expert.parameters():                               # open the zero-initialised paths
            prm.add_(torch.randn_like(prm) * 0.1)
    b = tiny_batch()
    b["text"] = p.vlm.tokenizer(["stack the red block", "stack the red block on the blue block"] * 2)
    out = p.vlm(b["images"], b["text"], b["state"])
    pad = ~out["prefix_valid"]
    assert pad[0].sum() == 4 and pad[1].sum() == 0                           # sample 0 has 4 pad slots
    t, c = torch.full((4,), 0.5), p.memory(out["z_hat"])
    v, _ = p.expert(b["actions"], t, out, c)
    junk = [tuple(torch.where(pad[:, None, :, None], 100 * torch.randn_like(x), x) for x in kv) for kv in out["prefix_kv"]]
    v_junk, _ = p.expert(b["actions"], t, {**out, "prefix_kv": junk}, c)
    assert torch.allclose(v, v_junk, atol=1e-5)
    valid_junk = [tuple(torch.where(~pad[:, None, :, None], x + torch.randn_like(x), x) for x in kv)
                  for kv in out["prefix_kv"]]
    assert not torch.allclose(v, p.expert(b["actions"], t, {**out, "prefix_kv": valid_junk}, c)[0], atol=1e-3)

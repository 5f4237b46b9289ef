"""The training command (fvla_drake/train.py): outputs and checkpoint layout, EMA export,
bit-exact --resume, refused resumes, the schedule, the data order, and DDP with 2 gloo
processes under torchrun.

Tiny synthetic data: 3 episodes of 40-42 frames, 32 x 32 views; the variant's tiny config;
global batch 16 (7 steps per epoch, so the longer runs cross an epoch boundary).
"""

from __future__ import annotations

import csv
import json
import math
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from fvla_drake import train as T
from fvla_drake.data.augment import ImageAugmentation
from fvla_drake.data.lerobot_v3 import DatasetSpec, LeRobotV3Writer
from fvla_drake.data.reader import LeRobotV3Dataset
from fvla_drake.data.synthetic import make_synthetic_episode
from fvla_drake.policy import load_pretrained

REPO = Path(__file__).resolve().parents[1]
TASKS = ("press_bottle", "clean_board", "assemble_gears")
IMAGE = (32, 32)
BATCH = 16
DDP_LOSS_RTOL = 1e-2
"""2 gloo processes vs 1 process, same global batch, same noise: each rank normalises its masked
flow loss by its own count of valid (non-padded) steps, and the MoE load-balancing loss is a
batch statistic, so DDP's mean of the rank losses (and gradients) is not exactly the global
batch's. Measured on this heavily padded set (30-step chunks in 40-frame episodes): 0.002 % at
step 1, 0.11 % and 0.17 % at steps 2 and 3. The step-1 loss is also checked exactly against the
mean of the per-rank losses computed in this process."""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("train_data") / "ds"
    writer = LeRobotV3Writer(root, DatasetSpec(image_shape=IMAGE))
    for i, task in enumerate(TASKS):
        writer.write_episode(make_synthetic_episode(task, seed=i, length=40 + i, image_shape=IMAGE), i)
    writer.finalize(expected_episodes=len(TASKS))
    return root


def make_cfg(data: Path, out: Path, **kw) -> T.TrainConfig:
    base = dict(variant="forcevla2", data=data, out=out, tiny=True, steps=6, batch_size=BATCH, warmup=2,
                save_every=3, log_every=1, num_workers=0, device="cpu", progress=False, precision="float32")
    base.update(kw)
    return T.TrainConfig(**base)


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


DETERMINISTIC_COLUMNS = ("step", "loss", "flow_loss", "transition_loss", "moe_aux_loss", "lr", "grad_norm", "epoch")


# ----------------------------------------------------------------------------- pure parts
def test_schedule_warmup_then_cosine_to_final_ratio():
    f = T.WarmupCosine(warmup=4, decay_steps=20, final_ratio=0.1)
    assert [f(s) for s in range(4)] == pytest.approx([0.2, 0.4, 0.6, 0.8])
    assert f(4) == pytest.approx(1.0)
    assert f(12) == pytest.approx(0.1 + 0.9 * 0.5)
    assert f(20) == pytest.approx(0.1) and f(25) == pytest.approx(0.1)
    decay = [f(s) for s in range(4, 21)]
    assert all(a >= b for a, b in zip(decay, decay[1:]))


def test_ema_update_rule():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2)
    ema = T.EMA(net, 0.99)
    old = {n: p.detach().clone() for n, p in net.named_parameters()}
    with torch.no_grad():
        for p in net.parameters():
            p.add_(1.0)
    ema.update(net)
    for n, p in net.named_parameters():
        torch.testing.assert_close(ema.shadow[n], 0.99 * old[n] + 0.01 * p.detach())
    assert ema.num_updates == 1


def test_batch_plan_is_seeded_and_shards_the_global_batch():
    plan = T.BatchPlan(100, 8, seed=42)
    assert plan.steps_per_epoch == 12 and plan.position(25) == (2, 1)
    e0, e1 = plan.epoch_batches(0), plan.epoch_batches(1)
    assert e0 == T.BatchPlan(100, 8, seed=42).epoch_batches(0)
    assert e0 != e1 and e0 != T.BatchPlan(100, 8, seed=43).epoch_batches(0)
    flat = sum(e0, [])
    assert len(set(flat)) == len(flat) == 96  # a permutation, the tail of < 1 batch dropped
    shards = [T.BatchPlan(100, 8, seed=42, rank=r, world_size=2).epoch_batches(0) for r in range(2)]
    assert all(len(b) == 4 for b in shards[0])
    assert [a + b for a, b in zip(*shards)] == e0  # rank r takes the r-th contiguous half
    with pytest.raises(T.TrainingError, match="not divisible"):
        T.BatchPlan(100, 8, seed=0, rank=0, world_size=3)
    with pytest.raises(T.TrainingError, match="fewer than one batch"):
        T.BatchPlan(5, 8, seed=0)


# ----------------------------------------------------------------------------- one run
def test_run_writes_checkpoints_final_log_and_plot(dataset, tmp_path):
    out = tmp_path / "run"
    rc = T.main(["--config", "forcevla2", "--tiny", "--data", str(dataset), "--out", str(out), "--steps", "4",
                 "--batch-size", str(BATCH), "--warmup", "1", "--save-every", "2", "--log-every", "1",
                 "--num-workers", "0", "--device", "cpu", "--no-progress"])
    assert rc == 0
    ck = out / T.CHECKPOINTS_DIR
    assert sorted(p.name for p in ck.iterdir()) == ["last", "step_000002", "step_000004"]  # no temp dirs
    assert os.readlink(ck / "last") == "step_000004"
    for name in ("step_000002", "step_000004"):
        assert load_pretrained(ck / name, variant="forcevla2").config.image_size == 32
    state = torch.load(ck / "step_000004" / T.TRAINING_STATE_FILE, weights_only=True)
    assert state["step"] == 4 and state["data"]["samples_seen"] == 4 * BATCH
    assert {"model", "optimizer", "scheduler", "ema", "rng", "data", "run"} <= set(state)

    # the exported weights are the EMA, not the raw weights
    final = load_file(out / T.FINAL_DIR / "model.safetensors")
    shadow = state["ema"]["shadow"]
    assert all(torch.equal(final[k], shadow[k]) for k in shadow)
    assert any(not torch.equal(final[k], state["model"][k]) for k in shadow)
    assert all(torch.equal(final[k], load_file(ck / "step_000004" / "model.safetensors")[k]) for k in final)

    # statistics and tokenizer from the dataset
    policy = load_pretrained(out / T.FINAL_DIR)
    ds = LeRobotV3Dataset(dataset, frame_cache="lru", load_frames=False)
    np.testing.assert_allclose(policy.stats["action"]["mean"], ds.action_chunk_stats()["mean"])
    np.testing.assert_allclose(policy.stats["observation.state"]["std"], ds.stats["observation.state"]["std"])
    tok = policy.tokenizer
    for prompt in [*ds.tasks, *ds.force_prompts]:
        assert tok.unk_id not in tok.encode(prompt), prompt

    rows = read_csv(out / T.LOSS_CSV)
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    header = list(rows[0])
    assert header[:3] == ["step", "loss", "flow_loss"]
    assert {"transition_loss", "moe_aux_loss", "gate_visual", "lr", "grad_norm", "samples_per_s", "step_s",
            "data_s"} <= set(header)
    assert all(math.isfinite(float(r["loss"])) and float(r["samples_per_s"]) > 0 for r in rows)
    assert float(rows[0]["lr"]) == pytest.approx(0.5 * 3e-4)  # warm-up 1: update 1 at peak / 2
    assert (out / T.LOSS_PNG).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((out / T.RUN_CONFIG_FILE).read_text())
    assert doc["train"]["seed"] == 42 and doc["policy"]["variant"] == "forcevla2"
    assert doc["policy"]["ema_decay"] == 0.99 and doc["dataset"]["frames"] == len(ds)


# ----------------------------------------------------------------------------- resume
def _assert_same_state(a: dict, b: dict) -> None:
    assert a["step"] == b["step"]
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    for k in a["ema"]["shadow"]:
        assert torch.equal(a["ema"]["shadow"][k], b["ema"]["shadow"][k]), k
    for i, s in a["optimizer"]["state"].items():
        for name, t in s.items():
            assert torch.equal(t, b["optimizer"]["state"][i][name]), (i, name)
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"]


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_resume_equals_uninterrupted_run_bit_for_bit(dataset, tmp_path, precision):
    steps = 10  # crosses the epoch boundary at step 7
    T.train(make_cfg(dataset, tmp_path / "a", steps=steps, save_every=5, precision=precision))
    T.train(make_cfg(dataset, tmp_path / "b", steps=steps, save_every=5, stop_after=4, num_workers=1,
                     precision=precision))
    assert not (tmp_path / "b" / T.FINAL_DIR).exists()
    assert T.last_checkpoint(tmp_path / "b").name == "step_000004"
    T.train(make_cfg(dataset, tmp_path / "b", steps=steps, save_every=5, resume=True, precision=precision))

    name = T.step_dir_name(steps)
    sa, sb = (torch.load(tmp_path / r / T.CHECKPOINTS_DIR / name / T.TRAINING_STATE_FILE, weights_only=True)
              for r in ("a", "b"))
    _assert_same_state(sa, sb)
    fa, fb = (load_file(tmp_path / r / T.FINAL_DIR / "model.safetensors") for r in ("a", "b"))
    assert fa.keys() == fb.keys() and all(torch.equal(fa[k], fb[k]) for k in fa)
    ra, rb = read_csv(tmp_path / "a" / T.LOSS_CSV), read_csv(tmp_path / "b" / T.LOSS_CSV)
    assert len(ra) == len(rb) == steps
    assert [[r[c] for c in DETERMINISTIC_COLUMNS] for r in ra] == [[r[c] for c in DETERMINISTIC_COLUMNS] for r in rb]


def test_resume_refuses_what_is_not_a_continuation(dataset, tmp_path):
    out = tmp_path / "run"
    T.train(make_cfg(dataset, out, steps=2, save_every=2))
    with pytest.raises(T.TrainingError, match="already holds a run; pass --resume"):
        T.train(make_cfg(dataset, out, steps=2))
    with pytest.raises(T.TrainingError, match="no checkpoint to resume"):
        T.train(make_cfg(dataset, tmp_path / "empty", resume=True))
    cases = [
        (dict(variant="pi0"), "trained with --config forcevla2, not --config pi0"),
        (dict(overrides={"vlm_depth": 2}), r"vlm_depth: checkpoint 1, now 2"),
        (dict(lr=1e-3), r"optimizer_lr: checkpoint 0.0003, now 0.001"),
        (dict(batch_size=8), r"batch_size: checkpoint 16, now 8"),
        (dict(steps=4), r"decay_steps: checkpoint 2, now 4.*--decay-steps"),
    ]
    for change, message in cases:
        kw = dict(steps=2, save_every=2, resume=True)
        kw.update(change)
        with pytest.raises(T.TrainingError, match=message):
            T.train(make_cfg(dataset, out, **kw))
    # the same run extended: allowed once the schedule length is fixed
    T.train(make_cfg(dataset, out, steps=3, decay_steps=2, save_every=2, resume=True))
    assert T.last_checkpoint(out).name == "step_000003"
    # the CLI reports the mismatch and exits with 2
    rc = T.main(["--config", "pi0", "--tiny", "--data", str(dataset), "--out", str(out), "--resume",
                 "--batch-size", str(BATCH), "--no-progress"])
    assert rc == 2


def test_the_state_shift_is_a_setting_of_the_run_off_by_default(dataset, tmp_path):
    from fvla_drake.data.augment import StateShift, Transforms
    assert T.TrainConfig(variant="forcevla2", data=dataset, out=tmp_path / "x").state_shift_m == 0.0
    cfg = make_cfg(dataset, tmp_path / "x", state_shift_m=0.015)
    ds = T._open_dataset(cfg, cfg.policy_config())
    assert isinstance(ds.transform, Transforms)
    assert isinstance(ds.transform.transforms[0], ImageAugmentation) and ds.transform.transforms[1] == StateShift(0.015)
    cfg = make_cfg(dataset, tmp_path / "x", state_shift_m=0.015, augment=False)
    assert T._open_dataset(cfg, cfg.policy_config()).transform == StateShift(0.015)
    with pytest.raises(T.TrainingError, match="--state-shift must be a distance >= 0"):
        make_cfg(dataset, tmp_path / "x", state_shift_m=-0.01)
    # a run resumes only with its own shift; a checkpoint from before the setting resumes with 0
    out = tmp_path / "run"
    T.train(make_cfg(dataset, out, steps=2, save_every=2, state_shift_m=0.01))
    with pytest.raises(T.TrainingError, match=r"state_shift_m: checkpoint 0.01, now 0.0"):
        T.train(make_cfg(dataset, out, steps=3, decay_steps=2, save_every=2, resume=True))
    assert T.TRAJECTORY_DEFAULTS["state_shift_m"] == 0.0
    # and it changes what the run learns from (the loss), not how much
    T.train(make_cfg(dataset, tmp_path / "plain", steps=2, save_every=2))
    shifted, plain = read_csv(out / T.LOSS_CSV), read_csv(tmp_path / "plain" / T.LOSS_CSV)
    assert len(shifted) == len(plain) == 2 and shifted[0]["loss"] != plain[0]["loss"]


# ----------------------------------------------------------------------------- DDP
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_losses_of_first_step(dataset: Path, cfg: T.TrainConfig, world: int) -> list[float]:
    """Each rank's loss at step 1, computed in this process (the reference of DDP's semantics)."""
    ds = LeRobotV3Dataset(dataset, frame_cache="lru", transform=ImageAugmentation(), seed=cfg.seed)
    policy = T._build_fresh(cfg, ds, cfg.policy_config())
    policy.train()
    losses = []
    for rank in range(world):
        plan = T.BatchPlan(len(ds), cfg.batch_size, cfg.seed, rank, world)
        ds.set_epoch(0)
        batch = torch.utils.data.default_collate([ds[i] for i in plan.epoch_batches(0)[0]])
        torch.manual_seed(T.derive_seed(cfg.seed, T.STREAM_TORCH, 0, rank))
        noise, t = T.flow_sample(policy, plan, 0, torch.device("cpu"))
        with torch.no_grad():
            losses.append(float(policy(batch, noise=noise, time=t)[0]))
    return losses


def test_ddp_two_gloo_processes_match_one_process(dataset, tmp_path):
    steps = 3
    args = ["--config", "forcevla2", "--tiny", "--data", str(dataset), "--steps", str(steps), "--batch-size",
            str(BATCH), "--warmup", "1", "--save-every", str(steps), "--log-every", "1", "--num-workers", "0",
            "--device", "cpu", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", "2",
           "--master-addr", "127.0.0.1", "--master-port", str(_free_port()),
           "-m", "fvla_drake.train", *args, "--out", str(tmp_path / "ddp")]
    proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ddp = tmp_path / "ddp"
    assert T.last_checkpoint(ddp).name == T.step_dir_name(steps)
    assert load_pretrained(ddp / T.FINAL_DIR).config.variant == "forcevla2"
    state = torch.load(ddp / T.CHECKPOINTS_DIR / T.step_dir_name(steps) / T.TRAINING_STATE_FILE, weights_only=True)
    assert state["world_size"] == 2

    assert T.main([*args, "--out", str(tmp_path / "one")]) == 0
    r2, r1 = read_csv(ddp / T.LOSS_CSV), read_csv(tmp_path / "one" / T.LOSS_CSV)
    assert len(r2) == len(r1) == steps
    l2, l1 = (np.array([float(r["loss"]) for r in rows]) for rows in (r2, r1))
    np.testing.assert_allclose(l2, l1, rtol=DDP_LOSS_RTOL)
    assert [r["lr"] for r in r2] == [r["lr"] for r in r1]
    # step 1 is exact: the mean of the two ranks' losses on their halves of the global batch
    cfg = make_cfg(dataset, tmp_path / "unused", steps=steps, warmup=1)
    assert l2[0] == pytest.approx(float(np.mean(_rank_losses_of_first_step(dataset, cfg, 2))), rel=1e-5)
    assert l1[0] == pytest.approx(_rank_losses_of_first_step(dataset, cfg, 1)[0], rel=1e-5)


def test_vision_init_starts_the_encoder_from_a_front_end_and_frozen_keeps_it(dataset, tmp_path):
    from safetensors.torch import load_file

    from fvla_drake.policy.configuration import make_config
    from fvla_drake.policy.pretrain import FRONT_END_WEIGHTS
    from fvla_drake.policy.testing import save_front_end
    fe = save_front_end(tmp_path / "fe", make_config("forcevla2"))
    run = T.train(make_cfg(dataset, tmp_path / "run", tiny=False, steps=2, save_every=2, vision_init=fe,
                           overrides={"vision_frozen": True}))
    trained = load_file(str(run / "model.safetensors"))
    for k, v in load_file(str(fe / FRONT_END_WEIGHTS)).items():
        assert torch.equal(trained[f"model.{k}"], v), k
    with pytest.raises(T.TrainingError, match="vision-init"):
        T.train(make_cfg(dataset, tmp_path / "run2", tiny=True, steps=1, vision_init=fe))   # tiny: other sizes


def test_the_precision_is_recorded_and_a_resume_must_keep_it(dataset, tmp_path):
    with pytest.raises(T.TrainingError, match="--precision must be one of float32, bfloat16"):
        make_cfg(dataset, tmp_path / "x", precision="fp16")
    assert T.TrainConfig(variant="forcevla2", data=dataset, out=tmp_path / "x").precision == "float32"
    assert T.TRAJECTORY_DEFAULTS["precision"] == "float32"      # what checkpoints from before the setting used
    out, f32 = tmp_path / "bf16", tmp_path / "f32"
    T.train(make_cfg(dataset, out, steps=2, save_every=2, precision="bfloat16"))
    T.train(make_cfg(dataset, f32, steps=2, save_every=2))
    assert json.loads((out / T.RUN_CONFIG_FILE).read_text())["train"]["precision"] == "bfloat16"
    assert json.loads((f32 / T.RUN_CONFIG_FILE).read_text())["train"]["precision"] == "float32"
    with pytest.raises(T.TrainingError, match=r"precision: checkpoint 'bfloat16', now 'float32'"):
        T.train(make_cfg(dataset, out, steps=3, decay_steps=2, save_every=2, resume=True))
    T.train(make_cfg(dataset, out, steps=3, decay_steps=2, save_every=2, resume=True, precision="bfloat16"))
    # bf16 changes the rounding of the products, not the loss being learnt (kept in float32)
    b, f = read_csv(out / T.LOSS_CSV)[:2], read_csv(f32 / T.LOSS_CSV)
    for x, y in zip(b, f):
        assert float(x["loss"]) != float(y["loss"])
        assert abs(float(x["loss"]) - float(y["loss"])) <= 0.02 * abs(float(y["loss"]))


def test_the_training_command_chooses_mkl_s_kernels_before_torch_and_records_them(dataset, tmp_path):
    from fvla_drake import mkl_dispatch as M
    runs = {}
    for choice in M.CHOICES:
        out = tmp_path / choice
        cmd = [sys.executable, "-m", "fvla_drake.train", "--config", "forcevla2", "--tiny", "--data", str(dataset),
               "--out", str(out), "--steps", "2", "--batch-size", str(BATCH), "--warmup", "1", "--save-every", "2",
               "--num-workers", "0", "--device", "cpu", "--no-progress", "--mkl-dispatch", choice]
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        doc = json.loads((out / T.RUN_CONFIG_FILE).read_text())
        state = torch.load(out / "checkpoints" / "step_000002" / "training_state.pt", weights_only=False)
        assert doc["train"]["mkl_dispatch"] == choice and doc["mkl_dispatch"] == state["mkl_dispatch"]
        runs[choice] = (doc["mkl_dispatch"], read_csv(out / T.LOSS_CSV))
    if M.applies_here() and M.compiler() is not None:
        assert runs["auto"][0] == M.CPU_FEATURES and runs["library"][0] == M.VENDOR_GENERIC
    else:
        assert runs["auto"][0] == runs["library"][0]
    # other kernels round the products differently, they do not train another model
    for a, b in zip(runs["auto"][1], runs["library"][1]):
        assert abs(float(a["loss"]) - float(b["loss"])) <= 1e-4 * abs(float(b["loss"]))
    bad = subprocess.run([sys.executable, "-m", "fvla_drake.train", "--config", "forcevla2", "--data", str(dataset),
                          "--out", str(tmp_path / "bad"), "--mkl-dispatch", "fast"], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode == 2 and "--mkl-dispatch: invalid choice: 'fast'" in bad.stderr


def test_the_mkl_choice_of_the_environment_is_the_command_s_default(dataset, tmp_path, monkeypatch):
    from fvla_drake import mkl_dispatch as M
    argv = ["--config", "forcevla2", "--data", str(dataset), "--out", str(tmp_path / "x")]
    monkeypatch.setenv(M.VARIABLE, "library")
    assert T.build_parser().parse_args(argv).mkl_dispatch == "library"
    assert T.build_parser().parse_args(argv + ["--mkl-dispatch", "auto"]).mkl_dispatch == "auto"
    monkeypatch.setenv(M.VARIABLE, "fast")               # refused by the run's settings, naming the option
    with pytest.raises(T.TrainingError, match="--mkl-dispatch must be one of auto, library"):
        T.config_from_args(T.build_parser().parse_args(argv))


def test_a_resume_on_other_mkl_kernels_continues_and_says_so(dataset, tmp_path, caplog):
    from fvla_drake import mkl_dispatch as M
    cfg = make_cfg(dataset, tmp_path / "x")
    other = M.CPU_FEATURES if M.status() != M.CPU_FEATURES else M.VENDOR_GENERIC
    with caplog.at_level("WARNING", logger="fvla_drake.train"):
        assert T.check_mkl_dispatch(cfg, {"mkl_dispatch": M.status()}) == M.status()
        assert not caplog.records
        T.check_mkl_dispatch(cfg, {"mkl_dispatch": other})
    assert f"trained with MKL's {other} kernels" in caplog.text


def test_the_bf16_forward_is_bf16_where_it_should_be_and_its_loss_float32():
    from fvla_drake.policy.configuration import make_config
    from fvla_drake.policy.modeling import build_policy
    from fvla_drake.policy.testing import SYNTHETIC_PROMPTS, synthetic_batch
    cfg = make_config("forcevla2", vlm_width=32, expert_width=32, vlm_depth=1, expert_depth=1)
    torch.manual_seed(0)
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS)).train()
    batch = synthetic_batch(cfg, 4, torch.Generator().manual_seed(0))
    seen = []
    hook = policy.model.action_out.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    with T.precision_context("bfloat16", torch.device("cpu")):
        loss, info = policy(batch)
    hook.remove()
    assert seen == [torch.bfloat16] and loss.dtype == torch.float32 and np.isfinite(info["loss"])
    loss.backward()
    assert all(p.grad is None or p.grad.dtype == torch.float32 for p in policy.parameters())
    with T.precision_context("float32", torch.device("cpu")):
        loss32, _ = policy(batch)
    assert loss32.dtype == torch.float32 and abs(float(loss32.detach()) - info["loss"]) <= 0.05 * float(loss32.detach())


def test_the_attention_kernel_is_chosen_by_the_cpu_and_kept_on_resume(dataset, tmp_path, monkeypatch):
    cpu = torch.device("cpu")
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
    assert T.auto_attention_kernel(cpu) == "math"
    assert T.auto_attention_kernel(torch.device("cuda")) == "default"
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX512")
    assert T.auto_attention_kernel(cpu) == "default"
    with pytest.raises(T.TrainingError, match="--attention must be one of auto, default, math"):
        make_cfg(dataset, tmp_path / "x", attention="flash")
    out = tmp_path / "math"
    T.train(make_cfg(dataset, out, steps=2, save_every=2, attention="math"))
    assert json.loads((out / T.RUN_CONFIG_FILE).read_text())["train"]["attention"] == "math"
    # auto on a resume keeps the checkpoint's kernel, whatever this CPU would choose
    T.train(make_cfg(dataset, out, steps=3, decay_steps=2, save_every=2, resume=True))
    assert json.loads((out / T.RUN_CONFIG_FILE).read_text())["train"]["attention"] == "math"
    with pytest.raises(T.TrainingError, match=r"attention: checkpoint 'math', now 'default'"):
        T.train(make_cfg(dataset, out, steps=4, decay_steps=2, save_every=2, resume=True, attention="default"))
    assert T.TRAJECTORY_DEFAULTS["attention"] == "default"      # what checkpoints from before the setting used
    # a fresh auto run on this (patched) AVX-512 CPU takes the default kernel
    T.train(make_cfg(dataset, tmp_path / "auto", steps=2, save_every=2))
    assert json.loads((tmp_path / "auto" / T.RUN_CONFIG_FILE).read_text())["train"]["attention"] == "default"
    # the kernel changes the rounding, not what is learnt
    m, d = read_csv(out / T.LOSS_CSV)[:2], read_csv(tmp_path / "auto" / T.LOSS_CSV)
    for a, b in zip(m, d):
        assert abs(float(a["loss"]) - float(b["loss"])) <= 1e-4 * abs(float(b["loss"]))

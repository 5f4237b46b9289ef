"""Does the learner notice a video encoding? The shipped checkpoint's offline action error on the
same frames of a v1 dataset sample, decoded from the v1 encoding (yuv444p CRF 10) and from a
re-encoding of those frames (PIX_FMT, CRF, GOP), with the same flow noise for both (issue 25 item 9):

    python benchmarks/video_encoding_check.py V1_DIR fvla_drake/checkpoints/forcevla2 yuv420p 26 8 10

(the arguments: v1 dataset, checkpoint, pixel format, CRF, frames per episode, keyframe interval).
Reads the v1 files with pyarrow directly (this code's reader refuses v1 datasets). Last line: JSON
(PSNR against the v1 frames; position (mm) and force (N) error of the first 5 predicted actions
against the recorded chunk, for each encoding; and the difference between the two predictions)."""
import json, sys, tempfile
from pathlib import Path
import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np, pyarrow.parquet as pq, torch
from fvla_drake.data.episode import prompt_time
from fvla_drake.data.lerobot_v3 import column_to_numpy
from fvla_drake.data.reader import reexpress_action_chunk
from fvla_drake.data.video import VideoConfig, _encode_once, decode_video
from fvla_drake.policy import load_pretrained
src, ckpt, pix, crf, gop = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], int(sys.argv[4]), int(sys.argv[6])
per_ep = int(sys.argv[5]) if len(sys.argv) > 5 else 8
torch.set_num_threads(1)
policy = load_pretrained(ckpt).eval()
H = policy.config.chunk_size
info = json.loads((src / "meta/info.json").read_text())
eps = pq.read_table(src / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
rng = np.random.default_rng(0)
err = {"v1": [], "v2": []}; ferr = {"v1": [], "v2": []}; dpred = []; dforce = []; ds_t = []; psnr = []
for r in eps:
    t = pq.read_table(src / info["data_path"].format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]))
    T = t.num_rows
    g = lambda n, s, dt="float32": column_to_numpy(t.column(n), s, dt)
    state, force, hist, act = g("observation.state", (8,)), g("observation.force", (6,)), g("observation.force_history", (30, 6)), g("action", (14,))
    sub, ts = g("subtask_index", (1,), "int64"), g("timestamp", (1,))
    pt = prompt_time(sub, ts); prompts = t.column("force_prompt").to_pylist()
    imgs = {"v1": {}, "v2": {}}
    for cam in ("left", "right", "wrist"):
        k = f"observation.images.{cam}"
        fr = decode_video(src / info["video_path"].format(video_key=k, chunk_index=r[f"videos/{k}/chunk_index"], file_index=r[f"videos/{k}/file_index"]))
        data = _encode_once(fr, 10, VideoConfig(pix_fmt=pix, crf=crf, gop=gop))
        with tempfile.NamedTemporaryFile(suffix=".mp4") as f:
            f.write(data); f.flush(); fr2 = decode_video(f.name)
        mse = np.mean((fr.astype(float) - fr2.astype(float)) ** 2); psnr.append(10 * np.log10(255 ** 2 / mse))
        imgs["v1"][k], imgs["v2"][k] = fr, fr2
    idx = np.sort(rng.choice(T, size=min(per_ep, T), replace=False))
    k_ = idx[:, None] + np.arange(H)[None]; pad = k_ >= T; rows = np.minimum(k_, T - 1)
    target = reexpress_action_chunk(act[rows], state[rows], state[idx])
    base = {"observation.state": torch.from_numpy(state[idx]), "observation.force": torch.from_numpy(force[idx]),
            "observation.force_history": torch.from_numpy(hist[idx]), "observation.prompt_time": torch.from_numpy(pt[idx]),
            "task": [r["tasks"][0]] * len(idx), "force_prompt": [prompts[i] for i in idx]}
    out = {}
    for v in ("v1", "v2"):
        b = dict(base, **{k: torch.from_numpy(np.ascontiguousarray(a[idx].transpose(0, 3, 1, 2))) for k, a in imgs[v].items()})
        with torch.no_grad():
            out[v] = policy.predict_action_chunk(b, generator=torch.Generator().manual_seed(int(r["episode_index"])))
        a_hat = out[v]["action"][:, :5].numpy(); valid = ~pad[:, :5]
        err[v].append(1e3 * np.linalg.norm(a_hat[..., :3] - target[:, :5, :3], axis=-1)[valid])
        ferr[v].append(np.linalg.norm(a_hat[..., 7:10] - target[:, :5, 7:10], axis=-1)[valid])
    dpred.append(1e3 * np.linalg.norm(out["v1"]["action"][:, :5, :3].numpy() - out["v2"]["action"][:, :5, :3].numpy(), axis=-1).ravel())
    dforce.append(np.linalg.norm(out["v1"]["action"][:, :5, 7:10].numpy() - out["v2"]["action"][:, :5, 7:10].numpy(), axis=-1).ravel())
    ds_t.append(np.abs(out["v1"]["transition"].numpy() - out["v2"]["transition"].numpy()).ravel())
    print(r["episode_index"], r["fvla/task_name"], flush=True)
cat = lambda x: np.concatenate(x)
res = {"encoding": f"{pix} crf{crf} gop{gop}", "frames": int(sum(len(x) for x in ds_t)), "psnr_vs_v1_dB_mean": round(float(np.mean(psnr)), 2),
       "psnr_min": round(float(np.min(psnr)), 2)}
for v in ("v1", "v2"):
    e, f = cat(err[v]), cat(ferr[v])
    res[f"position_error_mm_{v}"] = {"median": round(float(np.median(e)), 3), "mean": round(float(e.mean()), 3), "p90": round(float(np.percentile(e, 90)), 3)}
    res[f"force_error_N_{v}"] = {"median": round(float(np.median(f)), 3), "mean": round(float(f.mean()), 3)}
d = cat(dpred); res["v1_vs_v2_prediction_mm"] = {"median": round(float(np.median(d)), 3), "p90": round(float(np.percentile(d, 90)), 3), "max": round(float(d.max()), 3)}
res["v1_vs_v2_force_N_median"] = round(float(np.median(cat(dforce))), 4)
res["v1_vs_v2_transition_abs"] = {"median": round(float(np.median(cat(ds_t))), 4), "max": round(float(cat(ds_t).max()), 4)}
print(json.dumps(res))

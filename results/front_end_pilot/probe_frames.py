"""Usage: python results/front_end_pilot/probe_frames.py TRAIN_DATA TEST_DATA ENCODER...
(ENCODER: random, fe:FRONT_END_DIR or a checkpoint.)

Ridge from the CNN tokens of 2,000 frames (any time, augmentation off) of the training scenes to
the gear's world position (environment_state gear.x/y/z), tested on the held-out scenes' first frames."""
import json, sys, warnings
from pathlib import Path
warnings.simplefilter("ignore")
import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np, torch
from fvla_drake.data.reader import LeRobotV3Dataset, collate_samples
from fvla_drake.policy import load_pretrained
from fvla_drake.policy.configuration import make_config
from fvla_drake.policy.modeling import build_policy
from fvla_drake.policy.pretrain import load_front_end
torch.set_num_threads(1)
tr = LeRobotV3Dataset(sys.argv[1], chunk_size=30, verify=False)
te = LeRobotV3Dataset(sys.argv[2], chunk_size=30, verify=False)
cols = [tr.environment_state_names.index(n) for n in ("gear.x", "gear.y", "gear.z")]
idx_tr = np.random.default_rng(0).choice(len(tr), 2000, replace=False)
idx_te = [ep.from_index for ep in te.episodes]
def feats(pol, ds, idx, static_only):
    out = []
    names = list(pol.config.camera_names); views = [i for i, n in enumerate(names) if n != "wrist"] if static_only else list(range(len(names)))
    for k in range(0, len(idx), 50):
        b = collate_samples([ds[int(i)] for i in idx[k:k + 50]])
        with torch.no_grad():
            inp = pol.processor.prepare_inputs(b)
            bb, v = inp.images.shape[:2]
            z = pol.model.vision(inp.images.flatten(0, 1)).view(bb, v, -1, pol.config.vlm_width)[:, views]
        out.append(z.flatten(1).numpy())
    return np.concatenate(out)
ytr = tr.environment_state[idx_tr][:, cols].astype(np.float64); yte = te.environment_state[idx_te][:, cols].astype(np.float64)
res = {}
for name in sys.argv[3:]:
    torch.manual_seed(42)
    if name == "random" or name.startswith("fe:"):
        pol = build_policy(make_config("forcevla2"), [tr.episodes[0].task] + list(tr.force_prompts))
        if name.startswith("fe:"):
            load_front_end(pol, name[3:])
    else:
        pol = load_pretrained(name)
    pol.eval()
    r = {}
    for static in (False, True):
        xtr, xte = feats(pol, tr, idx_tr, static), feats(pol, te, idx_te, static)
        mu, sd = xtr.mean(0), xtr.std(0) + 1e-6
        xtr, xte = (xtr - mu) / sd, (xte - mu) / sd
        m = ytr.mean(0); K = xtr @ xtr.T
        best = {}
        for lam in (1e0, 1e1, 1e2, 1e3, 1e4):
            a = np.linalg.solve(K + lam * np.eye(len(ytr)), ytr - m)
            best[lam] = float(np.median(np.linalg.norm(xte @ (xtr.T @ a) + m - yte, axis=1))) * 1e3
        r["static" if static else "all"] = {str(k): round(v, 1) for k, v in best.items()}
    r["prior_mm"] = round(float(np.median(np.linalg.norm(yte - ytr.mean(0), axis=1))) * 1e3, 1)
    res[name] = r
    print(name, r, flush=True)
print(json.dumps(res))

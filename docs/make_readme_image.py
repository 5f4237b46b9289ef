"""The README's picture: one frame of a Meshcat replay, screenshotted by headless Chromium.

    python docs/make_readme_image.py [--task press_bottle] [--seed 0] [--time 5.5]
        [--policy expert] [--out docs/images/press_bottle_replay.png] [--chromium chromium]

Runs the scenario command with the hybrid demonstrator, or `--policy` (a checkpoint name or
directory: the scenarios' own option; `python -m fvla_drake.scenarios.<task> --policy P --seed S
--html ...`), adds a script to a copy of its replay that pauses the
animation at `--time` seconds of simulated time (press_bottle seed 0: inside the press subtask,
from about 4.2 s to 7.0 s), hides the grid and the control panel and sets the camera, and
saves a 1280 x 720 screenshot of that copy with headless Chromium (Debian:
`apt-get install chromium`). The replay itself is left as the scenario wrote it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

CAMERA_POSITION = (0.75, 0.45, 0.75)
"""Meshcat's camera position in its y-up frame (x, z_W, -y_W), m."""
CAMERA_TARGET = (0.3, 0.22, 0.0)
"""The orbit target, same frame, m."""
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--window-size=1280,720", "--virtual-time-budget=15000")


def frame_script(time_s: float) -> str:
    """HTML appended to the replay: after the recording has loaded, show the frame at `time_s`."""
    js = ("viewer.animator.pause();"
          f"viewer.animator.seek({time_s});"
          'viewer.set_property(["Grid"],"visible",false);'
          f'viewer.set_property(["Cameras","default","rotated","<object>"],"position",{list(CAMERA_POSITION)});'
          f"viewer.set_camera_target({list(CAMERA_TARGET)});"
          "viewer.controls.update();viewer.animator.mixer.update(0);viewer.set_dirty();")
    return ("<style>.dg{display:none !important}</style>"
            f"<script>setTimeout(function(){{try{{{js}}}catch(e){{document.title='ERR '+e;}}}},4000);</script>")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="press_bottle")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--time", type=float, default=5.5, help="simulated time of the frame, s")
    p.add_argument("--out", type=Path, default=Path("docs/images/press_bottle_replay.png"))
    p.add_argument("--chromium", default="chromium")
    p.add_argument("--policy", default="expert", help="the scenario's --policy (default: the demonstrator)")
    args = p.parse_args(argv)
    if shutil.which(args.chromium) is None:
        p.error(f"no '{args.chromium}' on PATH (Debian: apt-get install chromium; or pass --chromium PATH)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        replay = tmp / "replay.html"
        done = subprocess.run([sys.executable, "-m", f"fvla_drake.scenarios.{args.task}", "--policy", args.policy,
                               "--seed", str(args.seed), "--html", str(replay), "--quiet"],
                              check=True, capture_output=True, text=True)
        print(done.stdout.strip().splitlines()[-1])
        summary = json.loads(done.stdout.strip().splitlines()[-1])
        if args.time > summary["sim_time_s"]:
            p.error(f"--time {args.time} is past the trial's end ({summary['sim_time_s']} s)")
        text = replay.read_text()
        end = text.rfind("</body>")
        page = tmp / "frame.html"
        page.write_text(text[:end] + frame_script(args.time) + text[end:])
        args.out.parent.mkdir(parents=True, exist_ok=True)
        profile = tmp / "profile"
        subprocess.run([args.chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                        f"--screenshot={args.out.resolve()}", page.as_uri()],
                       check=True, capture_output=True, timeout=300)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

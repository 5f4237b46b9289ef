"""Deterministic mp4 encoding and whole-file decoding of uint8 RGB frame stacks (PyAV).

Determinism: the encoder runs single-threaded (x264's output depends on its thread count, and
the thread count is written into the stream's SEI) with fixed options and the container's
`bitexact` flag, and the RGB <-> YUV conversions are done here in numpy (`rgb_to_yuv`,
`yuv_to_rgb`, element by element: `_mix`), never by FFmpeg's swscale: PyAV 18's implicit swscale
conversion of rgb24 frames picked one of two outputs on a loaded machine (2 distinct files in 600
encodes of the same frames, measured), which broke byte-identical datasets.

libx264 runs its **AVX2 code path** (`VideoConfig.x264_asm`), not the AVX-512 one it picks by
itself on an AVX-512 CPU. That path (libx264 core 165, FFmpeg 8.1.3 in PyAV 18.1.1, Intel Xeon
Skylake-SP) reads uninitialised heap memory: with glibc's `MALLOC_PERTURB_` (which fills fresh
and freed heap memory with a chosen byte) set to 0, 85, 170 or 201, the same 30 frames gave four
different streams, each repeatable; on the AVX2 path one stream for all four. Without it the
stream depends on what the heap held: 51 of 400 encodes of one recorded 88-frame camera clip
gave one of 4 other streams (mostly among a process's first encodes, loaded machine or idle),
0 of 400 on the AVX2 path; a synthetic clip gave 0 in 1,500, so it depends on the content too.
Memcheck cannot see it (it does not emulate AVX-512) and finds nothing on the AVX2 path. Pinning
one instruction set has a second use: an Intel AVX-512 machine and an AMD AVX2 one run the same
x264 functions. A CPU without AVX2 falls back to x264's own choice (its files are another
machine's bytes).

`encode_video` still encodes each clip twice and returns the stream when the two agree; if they
ever differ it warns and encodes until one stream has come out `_AGREEMENT_AFTER_MISMATCH`
times, so a new source of nondeterminism shows itself instead of passing silently.
`tests/test_data_lerobot_v3.py` checks both, with the 30-frame clip (`tests/data/x264_clip.npz`).

Colour: ITU-R BT.601, limited ("TV") range, the default that players assume for untagged
standard-definition H.264; the streams are tagged so.
"""

from __future__ import annotations

import functools
import io
import os
import warnings
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from fvla_drake.cpu_dispatch import cpu_flags


class VideoDecodeError(RuntimeError):
    """A video file could not be decoded, or holds other frames than expected."""


@dataclass(frozen=True)
class VideoConfig:
    """Encoder settings of the dataset's videos.

    The defaults (benchmark v2) are H.264 4:2:0 at CRF 26 with a keyframe a second: about 2.8x
    smaller than v1's near-lossless 4:4:4 CRF 10, at an image quality the shipped checkpoint's
    actions do not notice (docs/dataset.md, "Size", has the measurements). A longer keyframe
    interval would save another ~20 %, but made libx264's rare run-to-run differences frequent
    (the module docstring), so the interval stays v1's.
    `mpeg4` is the fallback when the FFmpeg build has no libx264.
    """

    codec: str = "libx264"
    """`libx264` (preferred) or `mpeg4`; `"auto"` picks libx264 when available."""
    pix_fmt: str = "yuv420p"
    """Pixel format of the stream: `yuv420p` (chroma at half resolution; every player) or
    `yuv444p` (no chroma subsampling; v1's). mpeg4 supports only yuv420p, which it then uses."""
    crf: int = 26
    """x264 constant rate factor, 0 (lossless in YUV) .. 51; ignored by mpeg4."""
    qscale: int = 2
    """mpeg4 fixed quantiser, 1 (best) .. 31; ignored by libx264."""
    gop: int = 10
    """Keyframe interval, frames (1 s at 10 Hz): bounds a seeking reader's decode cost. 30 gave ~20 %
    smaller streams but one differing bitstream in ~30 encodes of a test clip (0 in 80 at 10),
    measured on x264's AVX-512 path, before `x264_asm` pinned AVX2."""
    preset: str = "medium"
    """x264 speed/size preset; does not change quality at fixed CRF much."""
    x264_asm: str = "AVX2"
    """libx264's instruction-set path: "AVX2" (x264's own flag set of that name) where the CPU has
    AVX2, FMA3, BMI1/2 and LZCNT, else x264's detection; "auto" is always x264's detection (on an
    AVX-512 CPU its AVX-512 path, which is not deterministic: the module docstring)."""
    extra_options: dict[str, str] = field(default_factory=dict)
    """Further codec options, passed as they are (an `x264-params` string is appended to the
    one `x264_asm` sets, so its own `asm=` wins)."""

    def resolved_codec(self) -> str:
        """The codec that will be used: `codec`, or for "auto" libx264 if present else mpeg4."""
        if self.codec == "auto":
            return "libx264" if "libx264" in av.codecs_available else "mpeg4"
        if self.codec not in av.codecs_available:
            raise ValueError(f"video codec {self.codec!r} is not in this FFmpeg build")
        return self.codec

    def resolved_pix_fmt(self) -> str:
        """The pixel format that will be used (mpeg4 knows only yuv420p)."""
        return "yuv420p" if self.resolved_codec() == "mpeg4" else self.pix_fmt

    def resolved_x264_asm(self) -> str:
        """The x264 `asm` value that will be used: "AVX2" or "auto" (see `x264_asm`)."""
        if self.x264_asm not in ("AVX2", "auto"):
            raise ValueError(f"VideoConfig.x264_asm must be 'AVX2' or 'auto', got {self.x264_asm!r}")
        if self.x264_asm == "AVX2" and not cpu_has_x264_avx2():
            return "auto"
        return self.x264_asm

    def codec_options(self) -> dict[str, str]:
        """The options dict handed to the encoder."""
        codec = self.resolved_codec()
        opts = {"g": str(self.gop), "threads": "1"}
        if codec == "libx264":
            opts.update({"crf": str(self.crf), "preset": self.preset})
            asm = self.resolved_x264_asm()
            params = [] if asm == "auto" else [f"asm={asm}"]
            if self.extra_options.get("x264-params"):
                params.append(self.extra_options["x264-params"])
            extra = {k: v for k, v in self.extra_options.items() if k != "x264-params"}
            if params:
                opts["x264-params"] = ":".join(params)
        else:
            opts.update({"flags": "+bitexact"})  # the fixed quantiser is set in encode_video
            extra = dict(self.extra_options)
        opts.update(extra)
        return opts

    def to_json(self) -> dict:
        return {
            "codec": self.resolved_codec(),
            "pix_fmt": self.resolved_pix_fmt(),
            "crf": self.crf,
            "qscale": self.qscale,
            "gop": self.gop,
            "preset": self.preset,
            "x264_asm": self.resolved_x264_asm() if self.resolved_codec() == "libx264" else "auto",
            "extra_options": dict(sorted(self.extra_options.items())),
        }


_X264_AVX2_FLAGS = ("avx2", "fma", "bmi1", "bmi2", "abm")
"""/proc/cpuinfo flags behind x264's "AVX2" set (abm: LZCNT)."""


@functools.lru_cache(maxsize=1)
def cpu_has_x264_avx2() -> bool:
    """Whether this CPU runs x264's "AVX2" flag set (AVX2, FMA3, BMI1, BMI2, LZCNT): from
    /proc/cpuinfo on Linux, else numpy's CPU features (AVX2 and FMA3); False off x86. Read once
    per process (every encode asks)."""
    flags = cpu_flags()
    if flags:
        return all(x in flags for x in _X264_AVX2_FLAGS)
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:
        return False
    return bool(features.get("AVX2") and features.get("FMA3"))


# ITU-R BT.601 limited range: Y in [16, 235], Cb/Cr in [16, 240], from R'G'B' in [0, 255].
_RGB_TO_YUV = np.array([
    [65.481, 128.553, 24.966],
    [-37.797, -74.203, 112.0],
    [112.0, -93.786, -18.214],
]) / 255.0
_YUV_OFFSET = np.array([16.0, 128.0, 128.0])
_YUV_TO_RGB = np.linalg.inv(_RGB_TO_YUV)


def _mix(x: np.ndarray, M: np.ndarray) -> np.ndarray:
    """[..., 3] float64 x times the 3 x 3 matrix M (x @ M.T), element by element in a fixed order.

    Not `@`: numpy hands matrix products to BLAS, whose kernels may sum the three products in
    another order (or fuse them) depending on the arrays' memory alignment, so the last bit, and
    after rounding a colour level now and then, could differ between runs of the same frames.
    The elementwise ufuncs here are exact IEEE operations whatever the alignment."""
    out = np.empty(x.shape, dtype=np.float64)
    for i in range(3):
        out[..., i] = x[..., 0] * M[i, 0] + x[..., 1] * M[i, 1] + x[..., 2] * M[i, 2]
    return out


def rgb_to_yuv(rgb: np.ndarray) -> np.ndarray:
    """[..., 3] uint8 RGB -> [..., 3] uint8 Y'CbCr (BT.601, limited range), rounded to nearest."""
    yuv = _mix(rgb.astype(np.float64), _RGB_TO_YUV) + _YUV_OFFSET
    return np.clip(np.rint(yuv), 0, 255).astype(np.uint8)


def yuv_to_rgb(yuv: np.ndarray) -> np.ndarray:
    """[..., 3] uint8 Y'CbCr (BT.601, limited range) -> [..., 3] uint8 RGB, clipped to [0, 255]."""
    rgb = _mix(yuv.astype(np.float64) - _YUV_OFFSET, _YUV_TO_RGB)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def _yuv_frame(rgb: np.ndarray, pix_fmt: str) -> av.VideoFrame:
    """An av.VideoFrame in `pix_fmt` (yuv444p or yuv420p) of one [H, W, 3] uint8 RGB image."""
    yuv = rgb_to_yuv(rgb)
    if pix_fmt == "yuv444p":
        return av.VideoFrame.from_ndarray(np.ascontiguousarray(yuv.transpose(2, 0, 1)),
                                          format="yuv444p")
    if pix_fmt == "yuv420p":  # chroma: the rounded mean of each 2 x 2 block
        H, W, _ = yuv.shape
        c = yuv[..., 1:].astype(np.float64).reshape(H // 2, 2, W // 2, 2, 2).mean(axis=(1, 3))
        c = np.clip(np.rint(c), 0, 255).astype(np.uint8)
        planar = np.concatenate([yuv[..., 0].reshape(-1), c[..., 0].reshape(-1),
                                 c[..., 1].reshape(-1)]).reshape(H * 3 // 2, W)
        return av.VideoFrame.from_ndarray(planar, format="yuv420p")
    raise ValueError(f"unsupported pixel format {pix_fmt!r} (yuv444p or yuv420p)")


def _plane(plane, height: int, width: int) -> np.ndarray:
    """One plane of a decoded frame as [height, width] uint8 (its line padding dropped)."""
    buf = np.frombuffer(memoryview(plane), dtype=np.uint8)
    return buf.reshape(-1, plane.line_size)[:height, :width]


def _frame_rgb(frame: av.VideoFrame) -> np.ndarray:
    """[H, W, 3] uint8 RGB of a decoded yuv444p / yuv420p frame, converted by `yuv_to_rgb`."""
    H, W = frame.height, frame.width
    fmt = frame.format.name
    if fmt in ("yuv444p", "yuvj444p"):
        yuv = np.stack([_plane(frame.planes[i], H, W) for i in range(3)], axis=-1)
    elif fmt in ("yuv420p", "yuvj420p"):  # chroma: nearest-neighbour upsampling
        h2, w2 = (H + 1) // 2, (W + 1) // 2
        y = _plane(frame.planes[0], H, W)
        cb, cr = (np.repeat(np.repeat(_plane(frame.planes[i], h2, w2), 2, 0), 2, 1)[:H, :W]
                  for i in (1, 2))
        yuv = np.stack([y, cb, cr], axis=-1)
    else:
        raise VideoDecodeError(f"unsupported decoded pixel format {fmt!r}")
    return yuv_to_rgb(yuv)


_AGREEMENT = 2
"""`encode_video` returns the stream once two encodes have produced it (the module docstring)."""
_AGREEMENT_AFTER_MISMATCH = 3
"""After any two encodes differed: how many times one stream must come out."""
_MAX_ENCODES = 9


def encode_video(frames: np.ndarray, fps: float, config: VideoConfig) -> bytes:
    """Encode `frames` [T, H, W, 3] uint8 RGB at `fps` (Hz) into mp4 bytes, deterministically.

    Frame i gets the presentation time i / fps (s). H and W must be even. The result is the
    stream two encodes agree on; after a mismatch (a warning), the first that came out
    `_AGREEMENT_AFTER_MISMATCH` times (the module docstring says why).

    Raises:
        RuntimeError: no stream came out often enough in `_MAX_ENCODES` encodes.
    """
    seen: dict[bytes, int] = {}
    for _ in range(_MAX_ENCODES):
        data = _encode_once(frames, fps, config)
        seen[data] = seen.get(data, 0) + 1
        if len(seen) == 2 and seen[data] == 1:
            warnings.warn(f"encode_video: two encodes of the same {len(frames)} frames differ "
                          f"(codec options {config.codec_options()}); encoding until one stream "
                          f"comes out {_AGREEMENT_AFTER_MISMATCH} times", RuntimeWarning, stacklevel=2)
        if seen[data] >= (_AGREEMENT if len(seen) == 1 else _AGREEMENT_AFTER_MISMATCH):
            return data
    raise RuntimeError(f"encode_video: {_MAX_ENCODES} encodes of the same frames gave "
                       f"{len(seen)} different bitstreams, none {_AGREEMENT_AFTER_MISMATCH} times")


def _encode_once(frames: np.ndarray, fps: float, config: VideoConfig) -> bytes:
    """One encode of `frames` (`encode_video` without the agreement check)."""
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"encode_video: expected [T, H, W, 3] uint8, got {frames.shape} {frames.dtype}")
    T, H, W, _ = frames.shape
    rate = Fraction(fps).limit_denominator(1000)
    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4", options={"fflags": "+bitexact"}) as container:
        codec = config.resolved_codec()
        stream = container.add_stream(codec, rate=rate, options=config.codec_options())
        stream.width, stream.height = W, H
        stream.pix_fmt = config.resolved_pix_fmt()
        stream.codec_context.thread_count = 1
        stream.codec_context.time_base = 1 / rate
        stream.codec_context.color_range = 1  # AVCOL_RANGE_MPEG: limited range
        stream.codec_context.colorspace = 6  # AVCOL_SPC_SMPTE170M: BT.601
        if codec == "mpeg4":  # fixed quantiser: the rate control may only pick qscale
            stream.codec_context.qmin = config.qscale
            stream.codec_context.qmax = config.qscale
        for i in range(T):
            vf = _yuv_frame(frames[i], stream.pix_fmt)
            vf.pts = i
            vf.time_base = 1 / rate
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return buf.getvalue()


def video_info(config: VideoConfig, height: int, width: int, fps: float) -> dict:
    """The `info` block of a video feature in meta/info.json, as LeRobot v3 writes it."""
    return {
        "video.height": int(height),
        "video.width": int(width),
        "video.codec": "h264" if config.resolved_codec() == "libx264" else "mpeg4",
        "video.pix_fmt": config.resolved_pix_fmt(),
        "video.is_depth_map": False,
        "video.fps": float(fps) if float(fps) != int(fps) else int(fps),
        "video.channels": 3,
        "has_audio": False,
    }


def decode_video(
    path: str | os.PathLike,
    expected_frames: int | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Decode every frame of an mp4 file into a [T, H, W, 3] uint8 RGB array.

    Args:
        path: the mp4 file.
        expected_frames: if given, the file must hold exactly this many frames.
        out: optional preallocated [T, H, W, 3] uint8 array (e.g. a memmap slice) to fill.

    Raises:
        VideoDecodeError: the file is unreadable, or its frame count or size is not the expected.
    """
    path = Path(path)
    frames: list[np.ndarray] = []
    n = 0
    try:
        with av.open(str(path), "r") as container:
            if not container.streams.video:
                raise VideoDecodeError(f"{path}: no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                rgb = _frame_rgb(frame)
                if out is not None:
                    if n >= out.shape[0]:
                        raise VideoDecodeError(f"{path}: more than {out.shape[0]} frames")
                    if rgb.shape != out.shape[1:]:
                        raise VideoDecodeError(
                            f"{path}: frame {n} is {rgb.shape}, expected {out.shape[1:]}"
                        )
                    out[n] = rgb
                else:
                    frames.append(rgb)
                n += 1
    except VideoDecodeError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as exc:  # corrupt or truncated file
        raise VideoDecodeError(f"{path}: cannot decode ({type(exc).__name__}: {exc})") from exc
    if expected_frames is not None and n != expected_frames:
        raise VideoDecodeError(f"{path}: decoded {n} frames, expected {expected_frames}")
    if out is not None:
        return out[:n]
    if not frames:
        raise VideoDecodeError(f"{path}: no frames")
    return np.stack(frames)

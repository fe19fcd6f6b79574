"""The protocol-independent half of the policy server: validate a decoded request, sample its action chunk
and check it, on batch sizes compiled at start-up.

A request (HTTP body or openpi observation after its key map) is a map ``{image: uint8 [B, H, W, 3] or
[H, W, 3], state: float [B, Ds] or [Ds], instruction: str | [str] (or instruction_id: int | int [B]),
embodiment: name | id | [B] names or ids (or embodiment_id, e.g. ``Policy.example_observation``'s int [B]),
seed?: int}`` with ``B <= limits.max_batch``; ``Ds`` is the rows' largest state width or the policy's padded
one (each row reads its embodiment's first values). The answer is ``{actions, embodiment, server_timing:
{queue_ms, infer_ms}}``: ``actions`` float32 ``[B, K, Da]`` (or ``[K, Da]``) in raw units when every row has one
action width, else a list of one ``[K, Da_i]`` array per row; ``embodiment`` the name, or a list per row when the
request gave one per row. A batch is padded to the next compiled size
(repeating its first row, zero noise), so no request compiles; non-finite actions are a ``ServerError``.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from agra_jax.serving.limits import Limits, RequestError, ServerError, TooLarge
from agra_jax.training.metrics import Progress

log = logging.getLogger("agra_jax.serve")
KEYS = {"image", "state", "instruction", "instruction_id", "embodiment", "embodiment_id", "seed"}


def _scalar(value):
    return value.item() if isinstance(value, np.generic | np.ndarray) and np.ndim(value) == 0 else value


def _embodiment_of(policy, value):
    value = _scalar(value)
    by_name = {e.name: e for e in policy.embodiments.values()}
    if isinstance(value, str) and value in by_name:
        return by_name[value]
    if isinstance(value, int) and not isinstance(value, bool) and value in policy.embodiments:
        return policy.embodiments[value]
    known = {e.name: e.embodiment_id for e in policy.embodiments.values()}
    raise RequestError(f"unknown embodiment {value!r}; known (name: id) {known}")


def _embodiments(policy, payload: dict, b: int, batched: bool) -> tuple[list, bool]:
    """The embodiment of every row -> ``(assets per row, per_row)``: one name or id for all rows, or (batched
    requests) a list / integer array of ``B``, one per row, as ``Policy.sample_actions`` takes."""
    key = "embodiment" if "embodiment" in payload else "embodiment_id" if "embodiment_id" in payload else None
    if key is None:
        raise RequestError("missing 'embodiment' (name or id, or one per row)")
    value = payload[key]
    if isinstance(value, np.ndarray) and value.ndim == 1 or isinstance(value, list | tuple):
        if not batched or len(value) != b:
            raise RequestError(f"'{key}' per row must hold {b} names or ids (one per image row), got {len(value)}")
        return [_embodiment_of(policy, v) for v in value], True
    return [_embodiment_of(policy, value)] * b, False


def _image(payload: dict, max_batch: int) -> tuple[np.ndarray, bool]:
    image = payload.get("image")
    if not isinstance(image, np.ndarray):
        raise RequestError("'image' must be a numpy array uint8 [B, H, W, 3] or [H, W, 3]")
    if image.ndim not in (3, 4) or image.shape[-1] != 3 or min(image.shape) == 0:
        raise RequestError(f"'image' must be [B, H, W, 3] or [H, W, 3], got shape {image.shape}")
    batched = image.ndim == 4
    if batched and image.shape[0] > max_batch:
        raise TooLarge(f"batch of {image.shape[0]} rows exceeds --max_batch={max_batch}")
    if image.dtype != np.uint8:
        raise RequestError(f"'image' must be uint8, got {image.dtype}")
    return (image if batched else image[None]), batched


def _instruction(policy, payload: dict, b: int) -> dict:
    if "instruction_id" in payload:
        ids = np.asarray(payload["instruction_id"]).reshape(-1)
        if ids.dtype.kind not in "iu" or len(ids) != b:
            raise RequestError(f"'instruction_id' must be {b} integer(s), got {payload['instruction_id']!r}")
        if ids.min() < 0 or ids.max() >= len(policy.instructions):
            raise RequestError(f"'instruction_id' out of range [0, {len(policy.instructions)})")
        return {"instruction_id": ids.astype(np.int32)}
    if "instruction" not in payload:
        raise RequestError(
            "missing 'instruction' (or 'instruction_id'; openpi: map a key to it or pass --default_instruction)"
        )
    text = payload["instruction"]
    texts = [text] if isinstance(text, str) else text
    if not isinstance(texts, list | tuple) or not all(isinstance(t, str) for t in texts) or len(texts) != b:
        raise RequestError(f"'instruction' must be a string or a list of {b} strings")
    if policy.config.text.kind != "hashed":
        bad = [t for t in texts if t not in policy.instructions]
        if bad:
            raise RequestError(f"instruction(s) not in the policy's text cache: {bad[:3]}")
    return {"instruction": list(texts)}


def parse_request(policy, payload, max_batch: int) -> tuple[dict, bool, int | None, list, bool]:
    """Validate a decoded request -> ``(policy observation, batched, seed, embodiment assets per row, per_row)``;
    the batch size is checked before anything is allocated."""
    if not isinstance(payload, dict):
        raise RequestError(f"request must be a msgpack map, got {type(payload).__name__}")
    unknown = sorted(set(payload) - KEYS, key=str)
    if unknown:
        raise RequestError(f"unknown request keys {unknown}; allowed {sorted(KEYS)}")
    image, batched = _image(payload, max_batch)
    b = image.shape[0]
    embs, per_row = _embodiments(policy, payload, b, batched)
    state = payload.get("state")
    if not isinstance(state, np.ndarray) or state.dtype.kind != "f":
        got = state.dtype if isinstance(state, np.ndarray) else type(state).__name__
        raise RequestError(f"'state' must be a float32/float64 array, got {got}")
    # each row reads its embodiment's first Ds values: the rows' widest state, or the policy's padded width
    widths = {max(e.state_dim for e in embs), policy.state_dim}
    names = sorted({e.name for e in embs})
    if (state.shape[:-1] != ((b,) if batched else ())) or state.shape[-1:] not in [(w,) for w in widths]:
        want = " or ".join(str([b, w] if batched else [w]) for w in sorted(widths))
        raise RequestError(f"'state' must be {want} for embodiment(s) {names}, got {list(state.shape)}")
    if not np.all(np.isfinite(state)):
        raise RequestError("'state' holds NaN or Inf")
    obs = {
        "image": image,
        "state": state.reshape(b, -1).astype(np.float32),
        "embodiment_id": np.asarray([e.embodiment_id for e in embs], np.int32),
        **_instruction(policy, payload, b),
    }
    seed = _scalar(payload.get("seed"))
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise RequestError(f"'seed' must be a non-negative integer, got {seed!r}")
    return obs, batched, seed, embs, per_row


def _pad(obs: dict, n: int) -> dict:
    """Repeat row 0 of every field ``n`` times at the end."""
    out = {}
    for key, value in obs.items():
        if isinstance(value, list):
            out[key] = value + value[:1] * n
        else:
            out[key] = np.concatenate([value, np.repeat(value[:1], n, axis=0)])
    return out


class ServedPolicy:
    """One loaded :class:`agra_jax.policy.Policy` behind ``limits``: compiles every served batch size on
    construction, then answers requests one inference at a time (``lock``)."""

    def __init__(self, policy, limits: Limits | None = None, seed: int = 0):
        self.policy, self.limits = policy, limits or Limits()
        self.batch_sizes = self.limits.batch_sizes()
        self.lock = threading.Lock()
        self.rng_lock = threading.Lock()
        self.rng = np.random.default_rng(seed)
        self.compile_s = self._compile()

    def _compile(self) -> float:
        """Run each served batch size once (both text paths), before any request arrives."""
        p, t0 = self.policy, time.perf_counter()
        progress = Progress(len(self.batch_sizes), enabled=True, unit="batch sizes compiled")
        progress.update(0, f"(batch sizes {list(self.batch_sizes)}, before the port opens)")
        for i, b in enumerate(self.batch_sizes):
            t = time.perf_counter()
            obs = p.example_observation(b)
            noise = {
                "action_noise": np.zeros(p.action_noise_shape(b), np.float32),
                "video_noise": np.zeros(p.video_noise_shape(b), np.float32),
            }
            p.sample_normalized(obs, **noise)
            by_id = {k: v for k, v in obs.items() if k != "instruction"}
            p.sample_normalized({**by_id, "instruction_id": np.zeros((b,), np.int32)}, **noise)
            progress.update(i + 1, f"(batch size {b}: {time.perf_counter() - t:.1f} s)")
        progress.close()
        return time.perf_counter() - t0

    def metadata(self) -> dict:
        p, lim = self.policy, self.limits
        return {
            "image_size": list(p.image_size),
            "state_dim": p.state_dim,
            "action_dim": p.action_dim,
            "action_horizon": p.cfg.action.action_horizon,
            "embodiments": {
                e.name: {"id": e.embodiment_id, "state_dim": e.state_dim, "action_dim": e.action_dim}
                for e in p.embodiments.values()
            },
            "instructions": list(p.instructions),
            "text_kind": p.config.text.kind,
            "batch_sizes": list(self.batch_sizes),
            "limits": {"max_batch": lim.max_batch, "max_bytes": lim.max_bytes, "max_elements": lim.max_elements},
        }

    def _noise(self, b: int, seed: int | None) -> tuple[np.ndarray, np.ndarray]:
        p = self.policy
        with self.rng_lock:  # a Generator is not thread-safe
            rng = self.rng if seed is None else np.random.default_rng(seed)
            a = rng.standard_normal(p.action_noise_shape(b)).astype(np.float32)
            v = rng.standard_normal(p.video_noise_shape(b)).astype(np.float32)
        return a, v

    def infer(self, payload) -> dict:
        """A decoded request -> its answer (see the module docstring)."""
        obs, batched, seed, embs, per_row = parse_request(self.policy, payload, self.limits.max_batch)
        b = obs["image"].shape[0]
        a_noise, v_noise = self._noise(b, seed)
        size = next(s for s in self.batch_sizes if s >= b)
        if size > b:
            obs = _pad(obs, size - b)
            a_noise = np.concatenate([a_noise, np.zeros((size - b, *a_noise.shape[1:]), np.float32)])
            v_noise = np.concatenate([v_noise, np.zeros((size - b, *v_noise.shape[1:]), np.float32)])
        t0 = time.perf_counter()
        with self.lock:
            t1 = time.perf_counter()
            try:
                normalized = self.policy.sample_normalized(obs, action_noise=a_noise, video_noise=v_noise)
            except ValueError as err:  # the policy's own input checks (e.g. an over-long hashed instruction)
                raise RequestError(str(err)) from err
            t2 = time.perf_counter()
        rows = [self._checked(normalized[i], e) for i, e in enumerate(embs)]
        if len({r.shape for r in rows}) == 1:  # one action width: one array [B, K, Da]
            actions = np.stack(rows) if batched else rows[0]
        else:  # rows of different widths: one [K, Da_i] array per row
            actions = rows
        timing = {"queue_ms": (t1 - t0) * 1e3, "infer_ms": (t2 - t1) * 1e3}
        names = [e.name for e in embs]
        return {"actions": actions, "embodiment": names if per_row else names[0], "server_timing": timing}

    def _checked(self, normalized: np.ndarray, emb) -> np.ndarray:
        """Un-normalise one row ``[K, Da_max]`` -> float32 ``[K, Da]``; non-finite values are a ``ServerError``."""
        bad = ~np.isfinite(normalized[..., : emb.action_dim])
        if bad.any():
            raise ServerError(
                f"the model produced {int(bad.sum())} non-finite normalised action values (NaN/Inf) for embodiment "
                f"{emb.name!r}: the checkpoint's weights or the inputs overflow"
            )
        ids = np.asarray([emb.embodiment_id])
        actions = self.policy.unnormalize(normalized[None], ids)[0, :, : emb.action_dim].astype(np.float32)
        bad = ~np.isfinite(actions)
        if bad.any():
            raise ServerError(
                f"un-normalising with embodiment {emb.name!r}'s action statistics gave {int(bad.sum())} non-finite "
                "values: its action_offset/action_scale in the checkpoint's assets are not finite or overflow float32"
            )
        return actions

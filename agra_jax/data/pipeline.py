"""The grain training pipeline: a weighted mixture of sources -> shuffled, per-process-sharded, resumable batches.

Batch contract (numpy, per process; the training step and the model rely on it)::

    video          uint8   [B, T, H, W, 3]  T = num_frames (17); frame 0 is the current frame
    state          float32 [B, Ds]          normalised, zero-padded to the max state dim
    state_mask     float32 [B, Ds]          1 on the source's real state dims
    actions        float32 [B, K, Da]       normalised, padded to the max action dim
    action_mask    float32 [B, K, Da]       0 on padded dims and on steps past the episode end
    embodiment_id  int32   [B]
    instruction_id int32   [B]              row of the text table (``data.text.load_text_table``)
    episode_index  int32   [B]              the dataset's episode index
    frame_index    int32   [B]              window start frame t

Text hand-off: samples carry only ``instruction_id``. The Cosmos-Reason1 embeddings of the (few, unique)
instructions are computed once offline (``python -m agra_jax.data.embed_text``) and loaded as one
device-resident table ``[num_instructions, 512, 100352]`` (bf16: ~100 MB per instruction); the jitted step
gathers ``table[instruction_id]`` on device, so no embedding crosses host->device per sample.

Sharding and order: each source's windows are permuted with ``seed``, reshuffled every epoch
(``MapDataset.shuffle`` before ``repeat``), mixed by weight (``MapDataset.mix``) into one global stream
that does not depend on the process count; process ``i`` of ``n`` keeps rows ``[i L, (i+1) L)`` of every
block of ``n L`` (:class:`BlockShard`, ``L`` = per-process batch), so the global batches -- and the losses --
are the same for 1 process or ``n`` (disjoint rows whose union is the stream); samples are decoded lazily
in ``map``, only by the process that owns them, and batched. Everything is a function of the seed, so the
iterator state is a counter:
``it.get_state()``/``it.set_state()``, or orbax via ``grain.checkpoint.CheckpointSave(it)`` /
``CheckpointRestore(it)`` (see ``save_iterator_state``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os

import grain
import numpy as np
import orbax.checkpoint as ocp

from agra_jax.config.errors import ConfigError, MissingPathError
from agra_jax.data.config import DataConfig, DataError, SourceConfig
from agra_jax.data.normalize import Normalizer, load_stats
from agra_jax.data.sources.base import Source
from agra_jax.data.sources.egodex import EgoDexSource
from agra_jax.data.sources.lerobot import LeRobotSource
from agra_jax.data.sources.rlds import RLDSSource
from agra_jax.data.windows import WindowSpec, augment, make_window, window_index

log = logging.getLogger(__name__)


def open_source(cfg: SourceConfig) -> Source:
    """Dispatch on ``cfg.format`` to the reader."""
    if cfg.format == "lerobot":
        return LeRobotSource(cfg)
    if cfg.format == "egodex":
        return EgoDexSource(cfg)
    if cfg.format == "rlds":
        return RLDSSource(cfg)
    raise ConfigError(f"SourceConfig.format: unknown {cfg.format!r}")


def _open_field(i: int, cfg: SourceConfig) -> Source:
    """Source ``i`` of ``data.sources``, its refusal naming the field: a dataset path that is not there, or a
    directory its reader cannot open (RLDS paths may be tfds names)."""
    field = f"data.sources[{i}].path"
    fix = f"point --config.data.sources (source {cfg.name!r}, format {cfg.format!r}) at the dataset's root"
    if cfg.format != "rlds" and not os.path.isdir(cfg.path):
        raise MissingPathError(f"{field}={cfg.path}: no such directory; {fix}")
    try:
        return open_source(cfg)
    except DataError as err:
        raise ConfigError(f"{field}={cfg.path}: not a {cfg.format} dataset ({err}); {fix}") from err


def good_episodes(source: Source, cfg: DataConfig) -> list[int]:
    """All episode positions, or (``skip_bad_episodes``) those that pass ``Source.check``, logging each skip."""
    positions = list(range(source.num_episodes))
    if not cfg.skip_bad_episodes:
        return positions
    good, skipped = [], 0
    for pos in positions:
        try:
            source.check(pos, videos=cfg.check_videos)
            good.append(pos)
        except DataError as err:
            skipped += 1
            log.warning("skipping bad episode: %s", err)
    log.warning("source %s: skipped %d of %d episodes", source.name, skipped, len(positions))
    if not good:
        raise DataError(f"source {source.name}: every episode is bad")
    return good


@dataclasses.dataclass
class Mixture:
    """The opened sources with everything a window needs; built once per process."""

    config: DataConfig
    sources: list[Source]
    positions: list[list[int]]
    normalizers: list[Normalizer]
    vocab: list[str]
    spec: WindowSpec

    @property
    def instruction_ids(self) -> dict[str, int]:
        return {s: i for i, s in enumerate(self.vocab)}

    @property
    def skipped_episodes(self) -> int:
        """Episodes left out by ``skip_bad_episodes`` (0 without it)."""
        return sum(src.num_episodes - len(pos) for src, pos in zip(self.sources, self.positions, strict=True))


def open_mixture(data_config, *, require_stats: bool = True) -> Mixture:
    """Open every source; check dims; load stats (``require_stats=False`` only for the stats command)."""
    cfg = DataConfig.from_any(data_config)
    sources = [_open_field(i, s) for i, s in enumerate(cfg.sources)]
    positions = [good_episodes(src, cfg) for src in sources]
    ds = max(src.state_dim for src in sources) if cfg.max_state_dim == 0 else cfg.max_state_dim
    da = max(src.action_dim for src in sources) if cfg.max_action_dim == 0 else cfg.max_action_dim
    for src in sources:
        if src.state_dim > ds or src.action_dim > da:
            raise ConfigError(
                f"DataConfig.max_state_dim/max_action_dim ({ds}/{da}) smaller than source {src.name}'s "
                f"{src.state_dim}/{src.action_dim}"
            )
    stats = load_stats(cfg.stats_path) if cfg.stats_path and require_stats else {}
    normalizers = []
    for i, src in enumerate(sources):
        modes = cfg.norm_modes(i) if require_stats else {}
        where = f"source {src.name} (stats file {cfg.stats_path or '<none: set data.stats_path>'})"
        if stats and src.name not in stats and set(modes.values()) - {"identity"}:
            raise DataError(
                f"stats file {cfg.stats_path} holds sources {sorted(stats)}, not {src.name!r}: it was written for "
                "another mixture; run `python -m agra_jax.data.stats --config=<this config>`"
            )
        dims = {"state": src.state_dim, "action": src.action_dim}
        normalizers.append(Normalizer(stats.get(src.name), modes, dims, src.key_slices, where))
    vocab = sorted(set().union(*(src.instructions() for src in sources)))
    spec = WindowSpec(
        cfg.num_frames, cfg.frame_stride, cfg.action_horizon, tuple(cfg.image_size), cfg.resize_mode, ds, da
    )
    return Mixture(cfg, sources, positions, normalizers, vocab, spec)


def instruction_vocab(data_config) -> list[str]:
    """Sorted unique instructions of the mixture: ``instruction_id`` indexes this list."""
    return open_mixture(data_config, require_stats=False).vocab


class _MakeWindow(grain.transforms.RandomMap):
    """``(episode position, frame)`` -> sample dict; optional augmentation from grain's per-element rng."""

    def __init__(self, mix: Mixture, i: int):
        self.source, self.normalizer, self.spec = mix.sources[i], mix.normalizers[i], mix.spec
        self.embodiment_id, self.ids = mix.config.embodiment_id(i), mix.instruction_ids
        self.aug = (mix.config.crop_scale, mix.config.color_jitter) if mix.config.augment else None

    def random_map(self, row, rng: np.random.Generator):
        pos, t = int(row[0]), int(row[1])
        sample = make_window(self.source, self.normalizer, self.spec, pos, t, self.embodiment_id, self.ids)
        if self.aug is not None:
            sample["video"] = augment(sample["video"], rng, *self.aug)
        return sample


def permute_windows(windows: np.ndarray, *, seed: int) -> np.ndarray:
    """The windows in a seeded permutation (the same on every process; :class:`BlockShard` splits later)."""
    return windows[np.random.default_rng(seed).permutation(len(windows))]


def source_datasets(mix: Mixture, *, seed: int) -> list[grain.MapDataset]:
    """Per source: all windows in a seeded permutation, reshuffled each epoch, repeated, decoded lazily."""
    out = []
    for i, src in enumerate(mix.sources):
        windows = permute_windows(window_index(src, mix.positions[i]), seed=seed + i)
        if len(windows) == 0:
            raise DataError(f"source {src.name}: no windows")
        ds = grain.MapDataset.source(windows).shuffle(seed=seed + 1000 + i).repeat(None)
        out.append(ds.random_map(_MakeWindow(mix, i), seed=seed + 2000 + i))
    return out


class BlockShard(grain.MapDataset):
    """Process ``i`` of ``n``'s rows of the global stream: element ``k`` is global element
    ``(k // L * n + i) * L + k % L`` (``L`` = per-process batch). Global batch ``g`` is therefore rows
    ``[g n L, (g + 1) n L)`` of one process-independent stream, split in process order: the same global
    batches for any process count, and each process decodes only its own rows."""

    def __init__(self, parent: grain.MapDataset, local_batch: int, process_index: int, process_count: int):
        super().__init__(parent)
        if not 0 <= process_index < process_count:
            raise ConfigError(f"process_index {process_index} not in [0, {process_count})")
        self._local, self._index, self._count = local_batch, process_index, process_count

    def __len__(self) -> int:
        return len(self._parent) // (self._local * self._count) * self._local

    def _global(self, k: int) -> int:
        g, r = divmod(k, self._local)
        return (g * self._count + self._index) * self._local + r

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        return self._parent[self._global(index)]

    def __str__(self) -> str:
        return f"BlockShard(local={self._local}, process={self._index}/{self._count})"


def make_train_iterator(
    data_config, *, batch_size_per_process: int, process_index: int, process_count: int, seed: int
) -> grain.DatasetIterator:
    """An endless, resumable grain iterator of batches in the contract above (numpy)."""
    mix = open_mixture(data_config)
    cfg = mix.config
    datasets = source_datasets(mix, seed=seed)
    weights = [s.weight for s in cfg.sources]
    ds = datasets[0] if len(datasets) == 1 else grain.MapDataset.mix(datasets, weights=weights)
    ds = BlockShard(ds, batch_size_per_process, process_index, process_count)
    it_ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=cfg.read_threads, prefetch_buffer_size=cfg.prefetch))
    it_ds = it_ds.batch(batch_size_per_process, drop_remainder=True)
    if cfg.num_workers > 0:
        it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=cfg.num_workers))
    return iter(it_ds)


def iterator_state_json(it: grain.DatasetIterator) -> str:
    """The iterator position as JSON (tiny); ``restore_iterator_state`` inverts it."""
    return json.dumps(it.get_state())


def restore_iterator_state(it: grain.DatasetIterator, state: str) -> None:
    it.set_state(json.loads(state))


def save_iterator_state(checkpoint_dir: str, step: int, it: grain.DatasetIterator) -> None:
    """Orbax: one ``CheckpointManager`` item ``data_iter`` through grain's handler (the training issue
    adds the same ``grain.checkpoint.CheckpointSave(it)`` to its ``args.Composite``)."""
    with ocp.CheckpointManager(checkpoint_dir, item_names=("data_iter",)) as mngr:
        mngr.save(step, args=ocp.args.Composite(data_iter=grain.checkpoint.CheckpointSave(it)))
        mngr.wait_until_finished()


def load_iterator_state(checkpoint_dir: str, step: int, it: grain.DatasetIterator) -> None:
    with ocp.CheckpointManager(checkpoint_dir, item_names=("data_iter",)) as mngr:
        mngr.restore(step, args=ocp.args.Composite(data_iter=grain.checkpoint.CheckpointRestore(it)))

"""Frames stored as images in parquet (lerobot's ``use_videos=False``; openpi's LIBERO / ALOHA conversions).

Each cell is the HF datasets ``Image()`` struct ``{bytes, path}``: the encoded file embedded in ``bytes``
(PNG, JPEG, whatever Pillow reads), or ``bytes`` null and ``path`` naming the file (relative to the dataset
root, under ``images/``). Pillow decodes; resizing is ``agra_jax.data.resize``'s, as for video frames.
"""

from __future__ import annotations

import io
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image, UnidentifiedImageError

from agra_jax.data.config import DataError


def decode_image(cell: dict | None, root: str, where: str) -> np.ndarray:
    """One ``{bytes, path}`` cell -> uint8 ``[H, W, 3]`` RGB. ``DataError`` names ``where`` and the image."""
    data, path = (cell or {}).get("bytes"), (cell or {}).get("path")
    if data is None:
        if not path:
            raise DataError(f"{where}: no image stored (neither bytes nor path)")
        what = path if os.path.isabs(path) else os.path.join(root, path)
        try:
            with open(what, "rb") as fh:
                data = fh.read()
        except FileNotFoundError as err:
            raise DataError(f"{where}: missing image file {what}") from err
        except OSError as err:
            raise DataError(f"{where}: cannot read image file {what}: {err}") from err
    else:
        what = f"{path!r} (embedded bytes)" if path else "(embedded bytes)"
    try:
        with Image.open(io.BytesIO(data)) as img:
            return np.asarray(img.convert("RGB"))
    except (OSError, ValueError, Image.DecompressionBombError) as err:  # truncated data, unknown format, ...
        reason = "not an image format Pillow reads" if isinstance(err, UnidentifiedImageError) else str(err)
        raise DataError(f"{where}: corrupt image {what}: {reason}") from err


def _group_bounds(pf: pq.ParquetFile) -> np.ndarray:
    md = pf.metadata
    return np.cumsum([0] + [md.row_group(g).num_rows for g in range(md.num_row_groups)])


def episode_rows(pf: pq.ParquetFile, episode_index: int | None) -> np.ndarray:
    """Row numbers of an episode in its parquet file in file order (``None``: the file is one episode).
    Packed files (v3.0) are searched only in the row groups whose ``episode_index`` statistics admit it."""
    bounds = _group_bounds(pf)
    if episode_index is None:
        return np.arange(bounds[-1])
    md = pf.metadata
    leaf = [md.schema.column(j).path for j in range(md.num_columns)].index("episode_index")
    rows = []
    for g in range(md.num_row_groups):
        st = md.row_group(g).column(leaf).statistics
        if st is not None and st.has_min_max and not st.min <= episode_index <= st.max:
            continue
        col = pf.read_row_group(g, columns=["episode_index"]).column(0).to_numpy()
        rows.append(bounds[g] + np.flatnonzero(col == episode_index))
    return np.concatenate(rows) if rows else np.zeros(0, np.int64)


def read_cells(pf: pq.ParquetFile, column: str, rows: np.ndarray) -> list[dict | None]:
    """The ``column`` cells of ``rows`` (file row numbers, any order), reading only their row groups."""
    bounds = _group_bounds(pf)
    group_of = np.searchsorted(bounds, rows, side="right") - 1
    groups = np.unique(group_of)
    table = pf.read_row_groups(groups.tolist(), columns=[column])
    start = dict(zip(groups.tolist(), np.cumsum([0] + [bounds[g + 1] - bounds[g] for g in groups])[:-1], strict=True))
    local = [start[g] + r - bounds[g] for g, r in zip(group_of.tolist(), rows.tolist(), strict=True)]
    return table.column(column).take(pa.array(local, pa.int64())).to_pylist()

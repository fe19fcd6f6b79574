"""The collective counter on compiled HLO: replica groups in their three spellings, loop trip counts, mesh axes,
bytes moved per chip; and on a program the TPU compiler partitioned (skipped without libtpu unless required)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from agra_jax.bench.collectives import collectives, mesh_axes_of, replica_groups, summarize, time_bounds

MESH = {"data": 2, "fsdp": 2}

ALL_GATHER = (
    "  %ag = bf16[1,256,512]{{1,2,0}} all-gather(%x), channel_id=2, "
    "replica_groups=mesh['axis_0'=2,'axis_1'=1,'axis_2'=2], device_ids=([2,2]T(1,0)) {{'axis_0'}}, "
    'dimensions={{1}}, metadata={{op_name="jit(step)/while/body/dot_general"}}'
).format()
HLO_TEMPLATE = """\
HloModule jit_step, entry_computation_layout={()->()}

%cond (p: (s32[], f32[8])) -> pred[] {
  %c = s32[]{:T(128)} constant(28)
  %g = s32[]{:T(128)} get-tuple-element(%p), index=0
  ROOT %lt = pred[]{:T(512)} compare(%g, %c), direction=LT
}

%all-reduce-scatter.1 (input: f32[256,512]) -> f32[128,512] {
  %all-reduce.9 = f32[256,512]{1,0} all-reduce(%input), channel_id=1, replica_groups={{0,1},{2,3}}, to_apply=%add
  ROOT %ds = f32[128,512]{1,0} dynamic-slice(%all-reduce.9, %i, %j), dynamic_slice_sizes={128,512}
}

%body (p: (s32[], f32[8])) -> (s32[], f32[8]) {
{all_gather}
  %f = f32[128,512]{1,0} fusion(%y), kind=kCustom, calls=%all-reduce-scatter.1
  ROOT %t = (s32[], f32[8]) tuple(%a, %b)
}

ENTRY %main () -> () {
  %w = (s32[], f32[8]) while(%init), condition=%cond, body=%body
  %ar-start = f32[1000]{0} all-reduce-start(%z), channel_id=3, replica_groups=[2,2]<=[2,2]T(1,0), to_apply=%add
  %ar-done = f32[1000]{0} all-reduce-done(%ar-start)
  ROOT %r = () tuple()
}
"""
HLO = HLO_TEMPLATE.replace("{all_gather}", ALL_GATHER)


def test_replica_group_spellings_and_mesh_axes():
    assert replica_groups("replica_groups={{0,1},{2,3}}", 4) == [[0, 1], [2, 3]]
    assert replica_groups("replica_groups=[2,2]<=[2,2]T(1,0)", 4) == [[0, 2], [1, 3]]
    mesh_form = "replica_groups=mesh['axis_0'=2,'axis_1'=1,'axis_2'=2], device_ids=([2,2]T(1,0)) {'axis_0'}"
    assert replica_groups(mesh_form, 4) == [[0, 1], [2, 3]]
    assert replica_groups("all-reduce(%x), to_apply=%add", 4) == [[0, 1, 2, 3]]
    assert mesh_axes_of([[0, 1]], MESH) == ("fsdp",)
    assert mesh_axes_of([[0, 2]], MESH) == ("data",)
    assert mesh_axes_of([[0, 1, 2, 3]], MESH) == ("data", "fsdp")


def test_counts_loops_bytes_and_kinds():
    rows = {r["instruction"]: r for r in collectives(HLO, MESH)}
    assert set(rows) == {"ag", "all-reduce.9", "ar-start"}  # the -done half is not counted again
    ag, rs, ar = rows["ag"], rows["all-reduce.9"], rows["ar-start"]
    assert (ag["kind"], ag["axes"], ag["executions"]) == ("all-gather", ("fsdp",), 28)  # inside the 28-trip loop
    assert ag["array_bytes"] == 256 * 512 * 2 and ag["moved_bytes"] == ag["array_bytes"] / 2
    # the all-reduce of an all-reduce-scatter fusion is the reduce-scatter it implements, called from the loop
    assert (rs["kind"], rs["executions"], rs["array_bytes"]) == ("reduce-scatter", 28, 256 * 512 * 4)
    assert (ar["kind"], ar["axes"], ar["executions"]) == ("all-reduce", ("data",), 1)
    assert ar["moved_bytes"] == 2 * (2 - 1) / 2 * 4000
    total = summarize(list(rows.values()))
    expected = 28 * (256 * 512 * 2 / 2 + 256 * 512 * 4 / 2) + 4000
    assert total["moved_gb"] == pytest.approx(expected / 1e9)
    bounds = time_bounds(total, flops_per_chip=459e12, peak_tflops=459.0, ici_gb_s=600.0)
    assert bounds["compute_s"] == pytest.approx(1.0) and bounds["comm_s"] == pytest.approx(expected / 1e9 / 600)
    assert bounds["mfu_ceiling_overlapped"] == 1.0 > bounds["mfu_ceiling_serial"]


def test_on_a_tpu_compiled_scan():
    """A scanned 4-layer FSDP matmul compiled by libtpu for v5p:2x2x1: the weight all-gathers run once per
    layer (4 executions, over fsdp) and the gradient is reduced over data."""
    from agra_jax.bench.topology import have_libtpu, topology_devices

    if not have_libtpu():
        if os.environ.get("AGRA_REQUIRE_LIBTPU") == "1":
            pytest.fail("AGRA_REQUIRE_LIBTPU=1 but libtpu is not installed")
        pytest.skip('libtpu not installed: pip install -e ".[tpu-aot]"')
    import jax
    import jax.numpy as jnp
    from jax.sharding import AxisType, NamedSharding
    from jax.sharding import PartitionSpec as P

    mesh = jax.make_mesh(
        (2, 2), ("data", "fsdp"), axis_types=(AxisType.Auto,) * 2, devices=topology_devices("v5p:2x2x1")
    )
    w_sh = NamedSharding(mesh, P(None, "fsdp", None))
    w = jax.ShapeDtypeStruct((4, 256, 512), jnp.float32, sharding=w_sh)
    x = jax.ShapeDtypeStruct((64, 256), jnp.float32, sharding=NamedSharding(mesh, P(("data", "fsdp"), None)))

    def grad(w, x):
        def loss(w):
            h, _ = jax.lax.scan(lambda h, wi: (jnp.tanh(h @ wi @ wi.T), None), x, w)
            return h.sum()

        return jax.grad(loss)(w)

    text = jax.jit(grad, out_shardings=w_sh).lower(w, x).compile().as_text()
    rows = collectives(text, dict(mesh.shape))
    gathers = [r for r in rows if r["kind"] == "all-gather"]
    assert gathers and all(r["axes"] == ("fsdp",) and r["executions"] == 4 for r in gathers)
    assert any(r["axes"] == ("data",) and r["kind"] in ("all-reduce", "reduce-scatter") for r in rows)
    assert np.isclose(summarize(rows)["moved_gb"], sum(r["moved_bytes"] * r["executions"] for r in rows) / 1e9)

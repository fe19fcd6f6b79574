"""bench_data: real-config windows (17 frames every 3rd step, K=48, 192x336) at a measured rate."""

from agra_jax.bench.data import bench_data


def test_bench_data_real_windows():
    r = bench_data(batch_size=2, num_batches=1)
    assert r["video_shape"] == (17, 192, 336, 3) and r["actions_shape"] == (48, 4)
    assert r["samples_per_s"] > 0 and r["samples_per_s_per_worker"] == r["samples_per_s"]

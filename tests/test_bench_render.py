"""bench render: rows in the benchmark format, and progress lines while it works."""

import io


def test_bench_render_rows_and_progress():
    from physcap_jax.bench.render import bench_render

    log = io.StringIO()
    rows = bench_render(batches=(2,), min_time=0.01, reference=False, progress=log)
    assert len(rows) == 1 and rows[0]["batch"] == 2 and rows[0]["per_s"] > 0
    assert rows[0]["cpu"] and rows[0]["compile_s"] > 0
    lines = log.getvalue().splitlines()
    assert len(lines) == 3 and "timing the rasterizer" in lines[1]
    assert lines[0].startswith("bench render: batch 2 (1/1): compiling")
    assert lines[-1].endswith("poses/s")

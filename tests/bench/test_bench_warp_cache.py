"""bench/warp_cache_aot.py on CPU: a module compiled ahead of time for sm_90 without a GPU, packed for the GPU machine."""

import io
import lzma
import tarfile


def test_pack_keeps_only_what_a_cuda_load_reads(tmp_path, load_bench):
    bench = load_bench("warp_cache_aot")
    cache = tmp_path / "cache" / "1.19.0"
    for name in ("wp_m_abc/wp_m_abc.sm90.ptx", "wp_m_abc/wp_m_abc.sm90.cubin", "wp_m_abc/wp_m_abc.meta",
                 "wp_m_abc/wp_m_abc.cu", "wp_m_def/wp_m_def.cpp", "wp_m_def/wp_m_def_x86.o", "wp_m_def/wp_m_def.meta"):
        (cache / name).parent.mkdir(parents=True, exist_ok=True)
        (cache / name).write_text(name)
    files, size = bench.pack_cuda_artifacts(cache, tmp_path / "out" / "cache.tar.xz")
    with tarfile.open(fileobj=io.BytesIO(lzma.decompress((tmp_path / "out" / "cache.tar.xz").read_bytes()))) as tar:
        names = sorted(tar.getnames())
        assert tar.extractfile("wp_m_abc/wp_m_abc.sm90.ptx").read() == b"wp_m_abc/wp_m_abc.sm90.ptx"
    assert names == ["wp_m_abc/wp_m_abc.meta", "wp_m_abc/wp_m_abc.sm90.cubin", "wp_m_abc/wp_m_abc.sm90.ptx"]
    assert files == 3 and size == (tmp_path / "out" / "cache.tar.xz").stat().st_size
    assert bench.cuda_artifacts(cache) == {"wp_m_abc/wp_m_abc.sm90.ptx", "wp_m_abc/wp_m_abc.sm90.cubin"}


def test_nvrtc_compiles_a_module_for_sm90_without_a_gpu(tmp_path, load_bench):
    """What the script relies on: Warp's NVRTC builds CUDA code with no driver, under the module's CUDA hash."""
    import warp as wp

    import qwm_newton.sim.kernels.commands  # noqa: F401  (defines the module's kernels)

    wp.init()
    bench = load_bench("warp_cache_aot")
    module = wp.get_module("qwm_newton.sim.kernels.commands")

    for use_ptx in (True, False):
        wp.compile_aot_module(module, arch=90, use_ptx=use_ptx, module_dir=str(tmp_path))
    built = sorted(p.name for p in tmp_path.iterdir())
    ident = module.get_module_identifier(block_dim=module.options["block_dim"])
    assert f"{ident}.sm90.ptx" in built and f"{ident}.sm90.cubin" in built
    assert (tmp_path / f"{ident}.sm90.ptx").read_text().lstrip().startswith("//")  # PTX text
    assert bench.cuda_artifacts(tmp_path) == {f"{ident}.sm90.ptx", f"{ident}.sm90.cubin"}


def test_stepping_the_scene_on_cpu_loads_the_modules_to_compile(load_bench):
    bench = load_bench("warp_cache_aot")
    env = bench.build_and_step(("go1",), 1, "cpu", 2)
    names = {m.name for m in bench.loaded_modules()}
    assert {"qwm_newton.sim.kernels.rewards", "qwm_newton.sim.kernels.locomotion", "mujoco_warp._src.forward"} <= names
    assert env.num_envs == 1 and env.episode_length_buf.tolist() == [0]  # reset after the steps

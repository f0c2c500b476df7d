"""What the command lines share: argparse's refusals in one line, and the kernel build timer."""

import pytest
import warp as wp

from symdex.cli import KernelBuildTimer, Parser, port, positive_int


@wp.kernel(module="unique")
def double(values: wp.array(dtype=float)):
    i = wp.tid()
    values[i] = 2.0 * values[i]


def test_the_kernel_build_timer_counts_compiling_and_not_loading_from_the_cache(tmp_path, monkeypatch):
    # Warp fills in its cache folder when it initialises: patched before that, the test would hand
    # back None to every later test of the process, whose kernels then have nowhere to load from.
    wp.init()
    monkeypatch.setattr(wp.config, "kernel_cache_dir", str(tmp_path))  # empty: the kernel is compiled
    values = wp.ones(4, dtype=float, device="cpu")
    with KernelBuildTimer() as compiling:
        wp.launch(double, dim=4, inputs=[values], device="cpu")
    double.module.unload()  # the next launch loads it again, from the cache
    with KernelBuildTimer() as loading:
        wp.launch(double, dim=4, inputs=[values], device="cpu")
    assert compiling.seconds > 0.0 and loading.seconds == 0.0
    assert values.numpy().tolist() == [4.0] * 4
    assert wp.config.log_level == wp.LOG_WARNING  # as the timer found it


def test_argparse_refuses_in_one_line(capsys):
    parser = Parser(prog="tool")
    parser.add_argument("--count", type=positive_int, required=True)
    parser.add_argument("--port", type=port)
    for argv, message in ((["--count", "0"], "error: argument --count: must be positive, got 0"),
                          (["--count", "1", "--port", "65536"], "a port is 0 (any free one) to 65535, got 65536"),
                          (["--count", "1", "--colour", "red"], "error: unrecognized arguments: --colour red"),
                          ([], "error: the following arguments are required: --count")):
        with pytest.raises(SystemExit) as stop:
            parser.parse_args(argv)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err and err.endswith("(--help lists the options)\n"), err
        assert len(err.splitlines()) == 1, err

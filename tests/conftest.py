import os
import tempfile

# No model hub in tests: a hub id must fail fast instead of retrying for minutes.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")
# Cached baseline evaluations (vlmagent.heldout) go to a fresh folder, not ~/.cache.
os.environ.setdefault("VLMAGENT_CACHE_DIR", tempfile.mkdtemp(prefix="vlmagent-cache-"))
# Torch's own thread count, never adapted to the load (vlmagent.threads): the exact-resume
# tests compare runs bit for bit, which a count changed mid-run would break on a busy
# machine. tests/test_threads.py sets the adaptive mode where it tests it.
os.environ.setdefault("VLMAGENT_THREADS", "torch")


# --- tiny local models (vlmagent.testing.tiny), built once per session -------------
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory):
    """``tiny_model_dir(family="idefics") -> Path``: a tiny random model directory,
    built on first use and shared by the whole session (load it with ``--model DIR``)."""
    built = {}

    def get(family: str = "idefics"):
        if family not in built:
            from vlmagent.testing.tiny import build_tiny_model

            built[family] = build_tiny_model(family, tmp_path_factory.mktemp(f"tiny-{family}"))
        return built[family]

    return get


@pytest.fixture(scope="session")
def tiny_idefics_dir(tiny_model_dir):
    """The tiny Idefics v1 (the paper's model class) directory."""
    return tiny_model_dir("idefics")


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch on one thread for a module (request it from a module-scoped autouse fixture).

    The trainer tests' nets are small: on 2 shared cores torch's second OpenMP thread mostly
    spins, and a busy machine made the learning test 10x slower with it (180 s against
    14 s). Module-wide, so module fixtures (reference runs) use the same thread count:
    float reductions, and so exact-resume comparisons, depend on it.
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _default_sigint() -> None:
    """Popen preexec_fn: give the child the default SIGINT disposition.

    A shell that starts the test run in the background sets SIGINT to "ignore", which
    children inherit; Python then installs no KeyboardInterrupt handler, and a Ctrl-C test
    would wait for a child that never stops.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.fixture
def default_sigint():
    """The ``preexec_fn`` for subprocesses that a test stops with SIGINT (Ctrl-C)."""
    return _default_sigint


@pytest.fixture(scope="module")
def loaded(tiny_model_dir):
    """``loaded(family) -> LoadedModel``: the tiny model of ``family`` loaded once per test
    module (through :func:`vlmagent.models.loading.load_model`, as real models)."""
    from vlmagent.models.loading import load_model

    cache = {}

    def get(family):
        if family not in cache:
            cache[family] = load_model(str(tiny_model_dir(family)))
        return cache[family]

    return get


@pytest.fixture
def two_processes(tmp_path):
    """``two_processes(script_text, out_dir) -> CompletedProcess``: run a training script on
    2 CPU processes with ``torch.distributed.run`` (gloo), one torch thread each."""
    import subprocess
    import sys

    def run(script_text: str, out):
        script = tmp_path / "ddp_train.py"
        script.write_text(script_text)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.run(
            [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
             "2", str(script), str(out)],
            capture_output=True, text=True, timeout=240, env=env,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        return proc

    return run

"""Devices: nothing in the model, the MC engine, training or evaluation is tied to the CPU.

The suite has no GPU, so it runs the library on a *stand-in device*: tensors that report
``device == meta`` (any device but the CPU would do; meta is one every build knows) while
a dispatch mode computes every op on the CPU data inside them. It behaves as CUDA does
where a hard-coded device would break:

- an op that mixes a device tensor with a CPU tensor of one or more dimensions fails (a
  CPU scalar is allowed, as CUDA allows it; a copy between devices and CPU index tensors
  are allowed, as on CUDA);
- ``.numpy()`` (or ``np.asarray``) of a device tensor fails; ``.cpu().numpy()`` works;
- a draw from a CPU generator straight onto the device fails (CUDA refuses it too).

So ``torch.zeros(n)`` without ``device=`` fails as soon as it meets the model's tensors,
as it would on a GPU, and every result is checked to be on the device. Since the data
are computed by the same CPU kernels, the stand-in run must also equal a plain CPU run
bit for bit: a second check that the device plumbing changes no random stream or number.

The command line's ``--device`` is tested for what this machine can show: ``cuda``
without CUDA is one error line and exit 1 before anything is written, ``auto`` runs on
the CPU.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten, tree_map

from alwork.data.bev import BevGrid
from alwork.model.checkpoint import load_checkpoint, weights_hash
from alwork.cli import main
from alwork.config.load import from_dict
from alwork.errors import ConfigError
from alwork.eval.records import uncertainty_records
from alwork.eval.run import predict
from alwork.uncertainty.mc import McFrame, as_detections, mc_over_samples, mc_predict
from alwork.model import ModelConfig
from alwork.data.samples import LabelRules, make_sample
from alwork.uncertainty.frame_scores import ScoringConfig, frame_scores
from alwork.config.settings import RuntimeSettings, Settings, settings_from_dict
from alwork.model.train import TrainConfig, build_detector, load_detector, resolved_config, train

# torch's fused Adam kernel exists for real devices only, not for the stand-in (meta), so
# training here runs Adam's loop on both sides of each comparison; CUDA has the kernel.

DEVICE = torch.device("meta")  # the stand-in device
GRID = BevGrid(x_range=(0.0, 16.0), y_range=(-8.0, 8.0), resolution=0.25)  # 64 x 64
RULES = LabelRules()
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="shows the behaviour without CUDA")


# ---- the stand-in device -----------------------------------------------------------------


class DeviceMismatch(AssertionError):
    """What CUDA would have refused."""


class OnDevice(torch.Tensor):
    """A tensor on the stand-in device: reports :data:`DEVICE`, holds CPU data in ``inner``."""

    inner: torch.Tensor

    @staticmethod
    def __new__(cls, inner: torch.Tensor) -> OnDevice:
        out = torch.Tensor._make_wrapper_subclass(
            cls, inner.shape, strides=inner.stride(), storage_offset=inner.storage_offset(),
            dtype=inner.dtype, device=DEVICE, requires_grad=inner.requires_grad,
        )
        out.inner = inner
        return out

    def __repr__(self) -> str:  # type: ignore[override]
        return f"OnDevice({self.inner!r})"

    @classmethod
    def __torch_dispatch__(cls, func, types, args=(), kwargs=None):
        # Outside on_device() (results checked after the block): the same rules apply.
        with on_device():
            return func(*args, **(kwargs or {}))


def _is_device(device) -> bool:
    return device is not None and torch.device(device).type == DEVICE.type


_MIX_ALLOWED = {torch.ops.aten.copy_.default}  # copies between devices, as CUDA does
_INDEX_OPS = {torch.ops.aten.index.Tensor, torch.ops.aten.index_put_.default,
              torch.ops.aten.index_put.default, torch.ops.aten._index_put_impl_.default}


class _Dispatch(TorchDispatchMode):
    """Runs every op on the CPU data; wraps the results of device ops; refuses mixing."""

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        flat, _ = tree_flatten((args, kwargs))
        on_device = any(isinstance(a, OnDevice) for a in flat)
        for a in flat:
            if isinstance(a, torch.Tensor) and not isinstance(a, OnDevice) and a.device.type == DEVICE.type:
                raise DeviceMismatch(f"{func}: a {DEVICE} tensor made past the stand-in (no data)")
        cpu = [a for a in flat if isinstance(a, torch.Tensor) and not isinstance(a, OnDevice) and a.dim() > 0]
        if func in _INDEX_OPS and isinstance(args[0], OnDevice):
            cpu = [a for a in cpu if not any(a is i for i in (args[1] or []))]  # CPU indices: fine on CUDA
        if on_device and cpu and func not in _MIX_ALLOWED:
            raise DeviceMismatch(f"{func}: mixes {DEVICE} tensors with CPU tensors of shape "
                                 f"{[tuple(t.shape) for t in cpu]}")
        target = kwargs.get("device")
        to_device = _is_device(target)
        if to_device:
            generator = kwargs.get("generator")
            if generator is not None:
                raise DeviceMismatch(f"{func}: a {generator.device} generator draws onto {DEVICE}")
            kwargs["device"] = torch.device("cpu")
        args, kwargs = tree_map(lambda a: a.inner if isinstance(a, OnDevice) else a, (args, kwargs))
        out = func(*args, **kwargs)
        if to_device or (on_device and target is None):
            return tree_map(lambda t: OnDevice(t) if type(t) is torch.Tensor else t, out)
        return out


def _int_list(x) -> bool:
    return isinstance(x, list) and all(isinstance(i, (int, bool)) for i in x)


def _index_lists(index):
    """List indices as CPU tensors: torch would build them on the device past the stand-in."""
    if _int_list(index):
        return torch.tensor(index)
    if isinstance(index, tuple):
        return tuple(torch.tensor(i) if _int_list(i) else i for i in index)
    return index


class _Functions(TorchFunctionMode):
    """The calls torch serves above the dispatcher: tensors from data, list indices,
    ``tolist`` and ``numpy``."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        if func in (torch.tensor, torch.as_tensor) and _is_device(kwargs.get("device")):
            kwargs["device"] = "cpu"
            return func(*args, **kwargs).to(DEVICE)
        if func is torch.Tensor.new_tensor and isinstance(args[0], OnDevice) and kwargs.get("device") is None:
            return args[0].inner.new_tensor(*args[1:], **kwargs).to(DEVICE)
        if func in (torch.Tensor.__getitem__, torch.Tensor.__setitem__) and isinstance(args[0], OnDevice):
            args = (args[0], _index_lists(args[1]), *args[2:])
        if func is torch.Tensor.tolist and isinstance(args[0], OnDevice):
            return args[0].inner.tolist()  # a copy to Python, as CUDA tensors allow
        if func in (torch.Tensor.numpy, torch.Tensor.__array__) and isinstance(args[0], OnDevice):
            raise DeviceMismatch(f".numpy() of a tensor on {DEVICE}: it needs .cpu() first")
        return func(*args, **kwargs)


@contextlib.contextmanager
def on_device():
    """Run the block with the stand-in device available as :data:`DEVICE`."""
    with _Functions(), _Dispatch():
        yield


def is_on_device(t) -> bool:
    return isinstance(t, OnDevice)


# ---- data ----------------------------------------------------------------------------------


def _bev(seed: int = 0, batch: int = 2) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    bev = torch.rand((batch, *GRID.shape), generator=g)
    return bev * (bev > 0.9)  # sparse, like a scan


def _samples(n: int = 3) -> list:
    """Frames with two yaw-0 cars each, points on their faces and a flat ground."""
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        boxes = np.array([[5.0 + 2 * i, -3.0, -0.98, 4.0, 1.7, 1.5, 0.0], [11.0, 4.0, -0.98, 4.2, 1.8, 1.5, 0.3]])
        parts = [np.column_stack([rng.uniform(0, 16, (1500, 2)) - [0, 8], np.full(1500, -1.73), np.full(1500, 0.2)])]
        for x, y, z, l, w, h, _ in boxes:
            u = rng.uniform(-0.5, 0.5, (300, 3)) * [l, w, h]
            u[:100, 2] = h / 2  # a roof
            parts.append(np.column_stack([u + [x, y, z], np.full(300, 0.5)]))
        out.append(make_sample(np.vstack(parts).astype(np.float32), boxes, ["Car", "Car"], GRID, RULES, f"{i:06d}"))
    return out


def _model(variant: str):
    # 40 test-time proposals and a zero floor: every path has detections to carry.
    cfg = ModelConfig(variant=variant, score_threshold=0.0, rpn_pre_nms_top_n_test=300,
                      rpn_post_nms_top_n_test=40)
    return build_detector(cfg, GRID, seed=0).eval()


def _tensors(obj) -> dict[str, torch.Tensor]:
    """The tensor fields of a dataclass or NamedTuple, by name."""
    if dataclasses.is_dataclass(obj):  # not asdict(): it would deep-copy the tensors
        items = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}.items()
    else:
        items = obj._asdict().items()
    return {k: v for k, v in items if isinstance(v, torch.Tensor)}


def _identical(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Bit for bit, NaN where the other has NaN (a model without a log-variance head)."""
    return a.dtype == b.dtype and a.shape == b.shape and torch.equal(a.isnan(), b.isnan()) and torch.equal(
        a.nan_to_num(0.0), b.nan_to_num(0.0))


def _assert_same(device_obj, cpu_obj) -> None:
    """Every tensor of ``device_obj`` is on the device and equals its CPU twin bit for bit."""
    got, want = _tensors(device_obj), _tensors(cpu_obj)
    assert got.keys() == want.keys()
    for name, t in got.items():
        assert is_on_device(t), f"{name} is on {t.device}, not on the model's device"
        assert _identical(t.cpu(), want[name]), name


# ---- the stand-in bites -------------------------------------------------------------------


def test_the_stand_in_refuses_what_cuda_refuses_and_allows_what_it_allows():
    with on_device():
        x = torch.ones(3).to(DEVICE)
        assert is_on_device(x * 2) and x.device == DEVICE
        with pytest.raises(DeviceMismatch, match="mixes"):
            x + torch.zeros(3)  # the bug this file is about: a factory without device=
        with pytest.raises(DeviceMismatch, match="numpy"):
            x.numpy()
        with pytest.raises(DeviceMismatch, match="numpy"):
            np.asarray(x)
        with pytest.raises(DeviceMismatch, match="generator"):
            torch.rand(3, generator=torch.Generator(), device=x.device)
        assert is_on_device(x + torch.zeros(3, device=x.device))
        assert is_on_device(x + torch.tensor([1.0, 2.0, 3.0], device=x.device))
        assert is_on_device(x + x.new_tensor([1.0, 2.0, 3.0]))
        assert is_on_device(x * torch.tensor(2.0))  # a CPU scalar is fine on CUDA too
        assert torch.equal(x[[0, 2]].cpu(), torch.ones(2)) and not is_on_device(x.cpu())
        assert x.cpu().numpy().tolist() == [1.0, 1.0, 1.0]
        x[torch.tensor([1])] = 5.0
        assert x.cpu().tolist() == [1.0, 5.0, 1.0]


# ---- the library on the stand-in ----------------------------------------------------------


@pytest.mark.parametrize("variant", ["baseline", "epistemic_aleatoric"])
def test_the_detector_runs_on_its_device_and_computes_what_the_cpu_does(variant):
    model, bev = _model(variant), _bev()
    with torch.no_grad():
        want = model(bev)
    with on_device(), torch.no_grad():
        model.to(DEVICE)
        assert model.device == DEVICE
        got = model(bev.to(DEVICE))
    assert len(got) == len(want) and sum(len(d.scores) for d in want) > 0
    for g, w in zip(got, want):
        _assert_same(g, w)


@pytest.mark.parametrize("variant", ["epistemic", "epistemic_aleatoric"])
def test_mc_dropout_runs_on_the_models_device_with_the_cpu_masks(variant):
    model, bev = _model(variant), _bev()
    want = mc_predict(model, bev, 4, seed=3, frame_keys=["a", "b"])
    with on_device():
        model.to(DEVICE)
        got = mc_predict(model, bev.to(DEVICE), 4, seed=3, frame_keys=["a", "b"])
        scores = [frame_scores(f, ScoringConfig()) for f in got]  # reads GPU frames too
        fused = as_detections(got)
    for g, w in zip(got, want):
        _assert_same(g, w)
    np.testing.assert_equal(scores, [frame_scores(f, ScoringConfig()) for f in want])  # NaN == NaN
    assert all(np.array_equal(a.boxes, b.boxes) for a, b in zip(fused, as_detections(want)))


def test_mc_over_samples_scores_on_the_device_and_returns_cpu_frames():
    model, samples = _model("epistemic"), _samples(3)
    want = mc_over_samples(model, samples, 3, seed=1, batch_size=2)
    with on_device():
        model.to(DEVICE)
        got = mc_over_samples(model, samples, 3, seed=1, batch_size=2)
    for g, w in zip(got, want):
        assert isinstance(g, McFrame)
        for name, t in _tensors(g).items():
            assert not is_on_device(t) and _identical(t, _tensors(w)[name]), name


def test_evaluation_predicts_on_the_device_and_hands_back_numpy():
    model, samples = _model("epistemic_aleatoric"), _samples(3)
    want = predict(model, samples, batch_size=2, score_floor=0.05)
    records_cpu = uncertainty_records(model, samples, 3, seed=0, batch_size=2, score_floor=0.05)
    with on_device():
        model.to(DEVICE)
        got = predict(model, samples, batch_size=2, score_floor=0.05)
        records = uncertainty_records(model, samples, 3, seed=0, batch_size=2, score_floor=0.05)
    assert sum(len(d.scores) for d in want) > 0
    for g, w in zip(got, want):
        assert isinstance(g.boxes, np.ndarray) and np.array_equal(g.boxes, w.boxes)
        assert np.array_equal(g.scores, w.scores)
    assert len(records_cpu) > 0 and records.equals(records_cpu)


def test_training_on_the_device_gives_the_cpu_weights_and_a_checkpoint_any_machine_loads(tmp_path):
    cfg = ModelConfig(variant="epistemic_aleatoric")
    steps = TrainConfig(fused_adam=False, steps=2, batch_size=2, lr=1e-3, checkpoint_every=1)
    samples = _samples(3)
    want = train(samples, GRID, cfg, steps, RULES, 0, tmp_path / "cpu.pt")
    with on_device():
        got = train(samples, GRID, cfg, steps, RULES, 0, tmp_path / "device.pt", device=DEVICE)
    assert got["history"] == want["history"]
    stored = load_checkpoint(tmp_path / "device.pt")  # no map_location needed: CPU tensors
    tensors = [t for t in stored["model_state"].values()]
    tensors += [t for s in stored["optimizer_state"]["state"].values() for t in s.values()]
    assert tensors and not any(is_on_device(t) for t in tensors)
    assert stored["weights_hash"] == weights_hash(want["model_state"])
    assert stored["runtime"] == {"device": "meta", "autocast": "none"}
    assert want["runtime"] == {"device": "cpu", "autocast": "none"}
    model, _ = load_detector(tmp_path / "device.pt")
    assert model.device == torch.device("cpu")


def test_a_checkpoint_from_the_device_resumes_on_the_cpu_as_if_never_interrupted(tmp_path):
    cfg = ModelConfig(variant="baseline", dropout=0.0)
    steps = TrainConfig(fused_adam=False, steps=4, batch_size=2, lr=1e-3, checkpoint_every=2)
    samples = _samples(3)
    whole = train(samples, GRID, cfg, steps, RULES, 0, tmp_path / "whole.pt")

    class Stop(Exception):
        pass

    def stop_after_two(n, info, calls=[]):  # noqa: B006 - a counter across calls
        calls.append(n)
        if len(calls) == 2:
            raise Stop

    with on_device(), pytest.raises(Stop):
        train(samples, GRID, cfg, steps, RULES, 0, tmp_path / "moved.pt", progress=stop_after_two, device=DEVICE)
    assert load_checkpoint(tmp_path / "moved.pt")["step"] == 2
    # The device is not part of the config: the CPU resumes the device's checkpoint.
    resumed = train(samples, GRID, cfg, steps, RULES, 0, tmp_path / "moved.pt")
    assert resumed["step"] == 4
    assert weights_hash(resumed["model_state"]) == weights_hash(whole["model_state"])


def _backend(run_dir, samples, device=None):
    """A round's backend whose frames are ``samples`` (served from its cache, no disk)."""
    from alwork.backends.detector import DetectorBackend
    from alwork.pool.store import FrameRef

    settings = Settings(
        seed=7, grid=GRID,
        model=ModelConfig(variant="epistemic", rpn_pre_nms_top_n_test=300, rpn_post_nms_top_n_test=40),
        train=TrainConfig(fused_adam=False, steps=2, batch_size=2, lr=1e-3, checkpoint_every=2),
        scoring=ScoringConfig(mc_samples=3, batch_size=2, prob_floor=0.0),
    )
    backend = DetectorBackend(settings, run_dir)
    if device is not None:
        backend.__dict__["device"] = device  # what the cached property would resolve
    refs = [FrameRef(10 + i, f"pool/{s.frame_id}", "mem", "sim", "urban", "pool", 2, None, 0)
            for i, s in enumerate(samples)]
    for ref, sample in zip(refs, samples):
        backend._samples[(ref.path, sample.frame_id, ref.label_path)] = sample
    return backend, refs


def test_a_round_trains_scores_and_evaluates_on_the_backends_device(tmp_path):
    samples = _samples(3)
    cpu, refs = _backend(tmp_path / "cpu", samples)
    assert cpu.device == torch.device("cpu")  # "auto" without CUDA
    want = cpu.train(refs, None, 0)
    want_scores, want_eval = cpu.score(want, refs), cpu.evaluate(want, "test_urban", refs)
    with on_device():
        backend, refs = _backend(tmp_path / "device", samples, DEVICE)
        got = backend.train(refs, None, 0)
        scores, evaluation = backend.score(got, refs), backend.evaluate(got, "test_urban", refs)
    assert load_checkpoint(got)["runtime"]["device"] == DEVICE.type  # trained there
    assert backend._detector(got).device == DEVICE  # and scored and evaluated there (cached)
    assert load_checkpoint(got)["weights_hash"] == load_checkpoint(want)["weights_hash"]
    features = np.stack(scores.pop("feature"))
    assert features.dtype == np.float32 and np.array_equal(features, np.stack(want_scores.pop("feature")))
    assert scores.equals(want_scores)
    np.testing.assert_equal(dict(evaluation.metrics), dict(want_eval.metrics))
    assert evaluation.per_frame.equals(want_eval.per_frame)


def test_bf16_autocast_trains_where_torch_supports_it(tmp_path):
    # The backend asks for it on CUDA only; here train() runs CPU autocast directly, so the
    # autocast path (float32 ROI align and losses between bf16 layers) is exercised.
    cfg = ModelConfig(variant="epistemic_aleatoric")
    steps = TrainConfig(fused_adam=False, steps=2, batch_size=2, lr=1e-3, checkpoint_every=2)
    out = train(_samples(2), GRID, cfg, steps, RULES, 0, tmp_path / "bf16.pt", autocast=torch.bfloat16)
    assert all(np.isfinite(h["total"]) for h in out["history"])
    assert out["runtime"]["autocast"] == "bfloat16"
    assert all(t.dtype == torch.float32 for t in out["model_state"].values() if t.is_floating_point())


# ---- [runtime] and --device ------------------------------------------------------------


def test_runtime_section_is_checked_and_defaults_to_auto_without_autocast():
    assert Settings().runtime == RuntimeSettings("auto", "none")
    s = settings_from_dict({"runtime": {"device": "cpu", "autocast": "bf16"}})
    assert s.runtime == RuntimeSettings("cpu", "bf16")
    with pytest.raises(ConfigError, match="runtime.device: 'gpu' is not one of"):
        settings_from_dict({"runtime": {"device": "gpu"}})
    with pytest.raises(ConfigError, match="runtime.autocast"):
        settings_from_dict({"runtime": {"autocast": "fp16"}})
    with pytest.raises(ConfigError, match="runtime.threads: unknown key"):
        settings_from_dict({"runtime": {"threads": 2}})
    with pytest.raises(ConfigError, match="runtime.device"):
        RuntimeSettings(device="tpu")  # type: ignore[arg-type]
    # bf16 applies on CUDA only: the CPU trains in float32 (bit-identical to "none").
    assert RuntimeSettings(autocast="bf16").autocast_dtype(torch.device("cpu")) is None
    assert RuntimeSettings(autocast="bf16").autocast_dtype(torch.device("cuda")) is torch.bfloat16


def test_the_runtime_is_no_part_of_what_a_checkpoint_or_round_zero_is_keyed_by(tmp_path):
    from alwork.study.design import Run
    from alwork.study.run import _round0_paths

    s = Settings()
    config = resolved_config(s.grid, s.model, s.train, s.labels, s.seed)
    assert "runtime" not in config
    other = replace(s, runtime=RuntimeSettings("cuda", "bf16"))
    paths = [_round0_paths(Run("x", "mi", 0, 1, settings), tmp_path) for settings in (s, other)]
    assert paths[0] == paths[1]
    # A config stored before [runtime] existed reads with its defaults.
    stored = from_dict(Settings, {"seed": 3}, "experiment e: ")
    assert stored.runtime == RuntimeSettings()


@NO_CUDA
def test_auto_takes_the_cpu_without_cuda_and_cuda_is_refused():
    assert RuntimeSettings().torch_device() == torch.device("cpu")
    assert RuntimeSettings("cpu").torch_device() == torch.device("cpu")
    with pytest.raises(ConfigError, match=r"^--device: 'cuda' asked for, but torch .* sees no usable GPU"):
        RuntimeSettings("cuda").torch_device("--device")


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _one_line(err: str, *parts: str) -> None:
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for p in parts:
        assert p in err, err


@NO_CUDA
def test_device_cuda_without_cuda_is_one_line_and_exit_1_before_anything_is_written(tmp_path, capsys, tiny_experiment):
    from alwork.config.load import to_dict
    from alwork.pool import create_experiment, open_db, status_table, transaction

    cfg = tiny_experiment()
    study_cfg = tiny_experiment("study.toml", study={"name": "t", "out": "{root}/reports"})
    db = f"sqlite:///{tmp_path}/new.sqlite"
    cases = [
        ["train", "--data", tmp_path / "nowhere", "--out", tmp_path / "a.pt", "--device", "cuda"],
        ["eval", "--checkpoint", tmp_path / "a.pt", "--data", tmp_path / "nowhere", "--device", "cuda"],
        ["init", "e", "--config", cfg, "--db", db, "--device", "cuda"],
        ["study", study_cfg, "--db", db, "--device", "cuda"],
    ]
    for argv in cases:
        code, _, err = _run(capsys, *argv)
        assert code == 1, argv
        _one_line(err, "error: --device: 'cuda' asked for", "use 'cpu' or 'auto'")
    assert not (tmp_path / "new.sqlite").exists() and not (tmp_path / "data").exists()
    assert not (tmp_path / "reports").exists() and not (tmp_path / "a.pt").exists()

    # round / run: the experiment's stored [runtime] is overridden, and refused alike.
    existing = f"sqlite:///{tmp_path}/old.sqlite"
    with transaction(open_db(existing, create=True)) as session:
        create_experiment(session, "e", 0, to_dict(Settings()))
    for command in ("round", "run"):
        code, _, err = _run(capsys, command, "e", "--db", existing, "--device", "cuda")
        assert code == 1
        _one_line(err, "--device: 'cuda' asked for")
    with transaction(open_db(existing), read_only=True) as s:
        assert status_table(s, "e").empty  # no round was started

    # From a config file, the message names the file and the key.
    (tmp_path / "gpu.toml").write_text('[runtime]\ndevice = "cuda"\n')
    code, _, err = _run(capsys, "train", "--data", tmp_path, "--out", tmp_path / "b.pt", "--config", tmp_path / "gpu.toml")
    assert code == 1
    _one_line(err, f"{tmp_path / 'gpu.toml'}: runtime.device: 'cuda' asked for")
    code, _, err = _run(capsys, "train", "--data", tmp_path, "--out", tmp_path / "b.pt", "--device", "gpu")
    assert code == 1
    _one_line(err, "--device: 'gpu' is not one of 'auto', 'cpu', 'cuda'")


@NO_CUDA
def test_device_auto_trains_on_the_cpu_here_and_bf16_is_noted_as_ignored(tmp_path, capsys, tiny_experiment):
    code, _, _ = _run(capsys, "sim", "--domain", "highway", "--frames", "1", "--seed", "0", "--out", tmp_path / "hw")
    assert code == 0
    cfg = tiny_experiment(runtime={"autocast": "bf16"})
    code, out, err = _run(capsys, "train", "--data", tmp_path / "hw", "--out", tmp_path / "m.pt",
                          "--config", cfg, "--device", "auto")
    assert code == 0, err
    assert "note: runtime.autocast = 'bf16' applies on CUDA only; training on cpu in float32" in err
    assert load_checkpoint(tmp_path / "m.pt")["runtime"] == {"device": "cpu", "autocast": "none"}

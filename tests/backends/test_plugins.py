"""Plug-in backends: ``[backend] factory`` / ``--backend`` by path or by registered name,
one-line refusals that write nothing, and the minimal backend of docs/backends.md run for
two rounds through the CLI."""

import re
from pathlib import Path

import pytest
from plugin_helpers import cli, register, tiny_config

from alwork.backends.detector import DetectorBackend
from alwork.errors import AlworkError, ConfigError, PluginError
from alwork.backends.plugins import backend_names, make_backend
from alwork.pool import open_db, status_table, transaction
from alwork.config.settings import BackendSettings, Settings

PLUGIN = '''
class Whole:
    def __init__(self, context):
        self.context = context
    def score(self, checkpoint, frames): ...
    def train(self, labeled, init_checkpoint, round_index): ...
    def planned_steps(self, labeled, round_index, from_checkpoint): ...
    def evaluate(self, checkpoint, split, frames): ...

class NoEvaluate:
    def score(self, checkpoint, frames): ...
    def train(self, labeled, init_checkpoint, round_index): ...

def make(context):
    return Whole(context)

def make_half(context):
    return NoEvaluate()

def make_broken(context):
    raise RuntimeError("no GPU on this host")

not_callable = 3
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """A module ``myplugin`` on sys.path, registered as backend ``mine`` by a package."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "myplugin.py").write_text(PLUGIN)
    register(site, "myplugin", {"alwork.backends": {"mine": "myplugin:make", "gone": "notthere:make"}})
    monkeypatch.syspath_prepend(str(site))
    return site


def _settings(factory: str, **options) -> Settings:
    return Settings(seed=11, backend=BackendSettings(factory, options))


def test_a_factory_by_path_gets_the_context_and_its_backend_is_used(plugin, tmp_path):
    backend = make_backend(_settings("myplugin:make", width=4), tmp_path / "runs", device="cpu")
    assert type(backend).__name__ == "Whole"
    ctx = backend.context
    assert (ctx.seed, dict(ctx.options), ctx.run_dir, ctx.device) == (11, {"width": 4}, tmp_path / "runs", "cpu")


def test_a_registered_name_loads_its_entry_point(plugin, tmp_path):
    assert type(make_backend(_settings("mine"), tmp_path)).__name__ == "Whole"
    assert backend_names()[:2] == ["detector", "external"] and "mine" in backend_names()


def test_the_builtin_detector_is_a_named_backend(tmp_path):
    assert isinstance(make_backend(Settings(), tmp_path), DetectorBackend)
    with pytest.raises(ConfigError, match=r"backend.options: the detector backend takes none, got \['width'\]"):
        make_backend(_settings("detector", width=4), tmp_path)


@pytest.mark.parametrize(
    ("factory", "message"),
    [
        ("nothere.mod:make", "backend factory 'nothere.mod:make': no module named 'nothere'"),
        ("myplugin:mkae", "module 'myplugin' has no attribute 'mkae'"),
        ("myplugin:make_broken", "backend factory 'myplugin:make_broken' raised RuntimeError: no GPU on this host"),
        ("myplugin:make_half", "backend 'myplugin:make_half' returned a NoEvaluate without planned_steps and "
         "evaluate (a backend needs score, train, planned_steps and evaluate; see docs/backends.md)"),
        ("myplugin:not_callable", "is a int, not a callable"),
        ("myplugin", "unknown backend 'myplugin' (registered: detector, external, gone, mine; "),
        ("gone", "(entry point 'gone') 'notthere:make': no module named 'notthere'"),
        ("myplugin:", "write it as package.module:callable"),
    ],
)
def test_what_is_missing_is_named_in_one_line(plugin, tmp_path, factory, message):
    with pytest.raises(PluginError) as info:
        make_backend(_settings(factory), tmp_path)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_a_refused_backend_writes_nothing(plugin, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    db = f"sqlite:///{tmp_path}/a.sqlite"
    for spec in ("nothere:make", "myplugin:make_half", "myplugin:make_broken"):
        assert cli("init", "e", "--config", tiny_config(tmp_path), "--db", db, "--backend", spec) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and spec in err[0]
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists()
    with transaction(open_db(db), read_only=True) as s, pytest.raises(AlworkError, match="unknown experiment 'e'"):
        status_table(s, "e")


def _doc_example() -> str:
    text = (Path(__file__).parents[2] / "docs" / "backends.md").read_text()
    section = text.split("## A complete minimal backend", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_documented_minimal_backend_runs_two_rounds(tmp_path, monkeypatch, capsys):
    site = tmp_path / "site"
    site.mkdir()
    (site / "minimal_backend.py").write_text(_doc_example())
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    db = f"sqlite:///{tmp_path}/a.sqlite"
    config = tiny_config(tmp_path)
    assert cli("init", "e", "--config", config, "--db", db, "--backend", "minimal_backend:make_backend") == 0
    # The stored [backend] factory serves the next rounds: no --backend given.
    assert cli("round", "e", "--db", db, "--strategy", "mi") == 0
    assert cli("run", "e", "--db", db, "--rounds", "1") == 0
    with transaction(open_db(db), read_only=True) as s:
        table = status_table(s, "e", metrics={"f1@0.5": "f1@0.5"})
    assert list(table["frames"]) == [3, 5, 7]
    # evaluate: f1@0.5 = n / (n + 10) of the n labeled frames the checkpoint was trained on.
    f1 = [c for c in table.columns if c.endswith("f1@0.5")]
    assert len(f1) == 2 and all(table[c].round(6).tolist() == [round(3 / 13, 6), round(5 / 15, 6), round(7 / 17, 6)]
                      for c in f1)
    assert (tmp_path / "runs" / "e" / "round_002.json").is_file()
    assert "e round 1 [mi] done" in capsys.readouterr().out


def test_study_backend_option_is_checked_before_anything_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("ALWORK_RUNS", str(tmp_path / "runs"))
    config = tiny_config(tmp_path, '\n[study]\nname = "s"\nout = "%s"\n' % (tmp_path / "reports"))
    assert cli("study", config, "--db", f"sqlite:///{tmp_path}/a.sqlite", "--backend", "nothere:make") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: backend factory 'nothere:make': no module named 'nothere' (is its package installed?)"]
    assert not (tmp_path / "data").exists() and not (tmp_path / "a.sqlite").exists()

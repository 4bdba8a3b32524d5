"""`trepang detector eval` writes its report as a run artifact, never into the package."""

from pathlib import Path

from shared.cli import main as trepang

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "services" / "detector" / "models" / "default.pt"


def test_eval_without_report_writes_into_runs(tmp_path, monkeypatch, capsys):
    root = tmp_path / "voc"
    assert trepang(["detector", "dataset", "--out", str(root), "--images", "6", "--seed", "3"]) == 0
    monkeypatch.chdir(tmp_path)
    models_before = sorted(p.name for p in DEFAULT_MODEL.parent.iterdir())
    assert trepang(["detector", "eval", "--model", str(DEFAULT_MODEL), "--data", str(root), "--split", "train",
                    "--no-progress"]) == 0
    reports = list((tmp_path / "runs").glob("detector-eval-*/report.md"))
    assert len(reports) == 1, list((tmp_path / "runs").rglob("*"))
    assert f"report in {reports[0].parent.relative_to(tmp_path)}" in capsys.readouterr().out
    assert sorted(p.name for p in DEFAULT_MODEL.parent.iterdir()) == models_before

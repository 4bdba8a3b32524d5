"""The `difficult` criterion on rendered examples, and the contact sheet that shows it."""

from __future__ import annotations

import cv2
import pytest

from services.detector.difficult_sheet import MIN_EASY_SIDE_PX, load_examples, sheet_rows


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from shared.cli import main as trepang

    root = tmp_path_factory.mktemp("difficult") / "sim"
    assert trepang(["sim", "dataset", "--out", str(root), "--images", "30", "--seed", "777"]) == 0
    return root


def test_rendered_boxes_are_difficult_exactly_when_small_or_faint(rendered):
    examples, line = load_examples(rendered)
    assert line == 10.0 and len(examples) > 100
    assert any(e.difficult for e in examples) and any(not e.difficult for e in examples)
    for e in examples:
        if e.side_px < MIN_EASY_SIDE_PX:
            assert e.difficult, e
        elif e.side_px > MIN_EASY_SIDE_PX:
            assert e.difficult == (e.contrast < line), e
        else:
            # 10 px in the VOC file is 9.5-10.5 px unrounded: the exporter's side may be either
            assert e.difficult or e.contrast >= line, e


def test_sheet_shows_each_side_of_both_lines(rendered, tmp_path):
    from shared.cli import main as trepang

    examples, line = load_examples(rendered)
    rows = sheet_rows(examples, line, per_row=6)
    small_hard, small_easy, faint_hard, faint_easy = (r.examples for r in rows)
    assert all(e.difficult and e.side_px < MIN_EASY_SIDE_PX and e.contrast >= line for e in small_hard)
    assert all(not e.difficult and e.side_px >= MIN_EASY_SIDE_PX for e in small_easy)
    assert all(e.difficult and e.side_px > MIN_EASY_SIDE_PX and line - 3 <= e.contrast < line for e in faint_hard)
    assert all(not e.difficult and line <= e.contrast <= line + 3 for e in faint_easy)
    assert all(len(r.examples) >= 2 for r in rows), [(r.title, len(r.examples)) for r in rows]
    out = tmp_path / "sheet.jpg"
    assert trepang(["detector", "difficult-sheet", "--data", str(rendered), "--out", str(out), "--per-row", "6"]) == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > 6 * 96 and out.stat().st_size < 500 * 1024


def test_sheet_of_a_folder_without_contrast_is_a_clear_error(tmp_path, capsys):
    from shared.cli import main as trepang

    (tmp_path / "voc").mkdir()
    assert trepang(["detector", "difficult-sheet", "--data", str(tmp_path / "voc"), "--out", str(tmp_path / "s.jpg")]) == 2
    assert "dataset.json" in capsys.readouterr().err

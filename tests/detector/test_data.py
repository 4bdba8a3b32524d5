"""The VOC loader (URPC names, coordinates, splits, bad files) and augmentation."""

import random

import cv2
import numpy as np
import pytest

from services.detector.classes import map_name
from services.detector.data import AugmentConfig, DatasetError, VOCDataset, augment, parse_voc_xml
from tests.detector.voc_maker import make_voc

URPC_XML = """<annotation><filename>000001.jpg</filename>
<size><width>640</width><height>480</height><depth>3</depth></size>
<object><name>holothurian</name><difficult>0</difficult><bndbox><xmin>11</xmin><ymin>21</ymin><xmax>40</xmax><ymax>60</ymax></bndbox></object>
<object><name>echinus</name><difficult>1</difficult><object_id>17</object_id><bndbox><xmin>100</xmin><ymin>100</ymin><xmax>130</xmax><ymax>130</ymax></bndbox></object>
<object><name>starfish</name><bndbox><xmin>1</xmin><ymin>1</ymin><xmax>5</xmax><ymax>5</ymax></bndbox></object>
<object><name>scallop</name><object_id>not-a-number</object_id><bndbox><xmin>200</xmin><ymin>200</ymin><xmax>249</xmax><ymax>249</ymax></bndbox></object>
</annotation>"""


def test_urpc_names_and_voc_coordinates(tmp_path):
    path = tmp_path / "a.xml"
    path.write_text(URPC_XML)
    skipped = __import__("collections").Counter()
    ann = parse_voc_xml(path, ("sea_cucumber", "sea_urchin", "scallop"), skipped)
    assert ann.labels.tolist() == [0, 1, 2]
    assert ann.difficult.tolist() == [False, True, False]
    # the simulator's organism identity where there is one (URPC's files have none: -1)
    assert ann.object_ids.tolist() == [-1, 17, -1]
    # 1-based inclusive xmin=11..xmax=40 is 30 pixels wide: 0-based [10, 40)
    assert ann.boxes[0].tolist() == [10.0, 20.0, 40.0, 60.0]
    assert ann.boxes[2, 2] - ann.boxes[2, 0] == 50.0
    assert skipped == {"starfish": 1}
    # with starfish in the class list it is kept, not skipped
    ann2 = parse_voc_xml(path, ("sea_cucumber", "sea_urchin", "scallop", "starfish"))
    assert ann2.labels.tolist() == [0, 1, 3, 2]
    assert map_name("Holothurian", ("sea_cucumber",)) == "sea_cucumber"
    assert map_name("waterweeds", ("sea_cucumber",)) is None


def test_dataset_reads_a_voc_folder_and_its_splits(tmp_path):
    root = make_voc(tmp_path / "voc", 10, seed=3, size=(320, 240),
                    splits={"train": 0.6, "val": 0.2, "test": 0.2},
                    names={"sea_cucumber": "holothurian", "sea_urchin": "echinus"})
    train, test = VOCDataset(root, "train"), VOCDataset(root, "test")
    assert (len(train), len(test)) == (6, 2)
    s = train[0]
    assert s.image.shape == (240, 320, 3) and s.image.dtype == np.uint8
    assert len(s.boxes) == len(s.labels) >= 1
    assert sum(train.class_counts().values()) > 0 and not train.skipped
    with pytest.raises(DatasetError, match="no split 'trainval'"):
        VOCDataset(root, "trainval")


def test_bad_annotation_is_named(tmp_path):
    root = make_voc(tmp_path / "voc", 2, size=(160, 120))
    bad = sorted((root / "Annotations").glob("*.xml"))[0]
    bad.write_text("<annotation><object><name>scallop</name><bndbox><xmin>x</xmin></bndbox></object>")
    with pytest.raises(DatasetError, match=bad.name):
        VOCDataset(root, "train")


def test_augmentation_keeps_boxes_inside_and_matching():
    rng = random.Random(0)
    image = np.full((240, 320, 3), 100, np.uint8)
    image[50:100, 60:140] = 250
    boxes = np.array([[60, 50, 140, 100]], np.float32)
    cfg = AugmentConfig(crop_prob=1.0)
    for _ in range(30):
        out, b, labels = augment(image, boxes, np.array([1]), cfg, rng)
        assert out.shape == image.shape
        assert len(b) == len(labels)
        if len(b):
            assert (b[:, 0] >= 0).all() and (b[:, 2] <= 320).all() and (b[:, 3] <= 240).all()
            # the bright patch is still under the box (flips and crops move both together)
            x0, y0, x1, y1 = b[0].astype(int)
            inside = out[y0 + 2:y1 - 2, x0 + 2:x1 - 2].mean()
            assert inside > out.mean()


def test_difficult_boxes_are_left_out_of_training_unless_asked_for(tmp_path):
    from services.detector.data import AugmentConfig, VOCDataset

    root = tmp_path / "voc"
    (root / "ImageSets" / "Main").mkdir(parents=True)
    (root / "JPEGImages").mkdir()
    (root / "Annotations").mkdir()
    cv2.imwrite(str(root / "JPEGImages" / "a.jpg"), np.full((64, 64, 3), 90, np.uint8))
    objects = "".join(f"<object><name>scallop</name><difficult>{d}</difficult><bndbox><xmin>{x}</xmin><ymin>10</ymin>"
                      f"<xmax>{x + 19}</xmax><ymax>29</ymax></bndbox></object>" for d, x in ((0, 5), (1, 35)))
    (root / "Annotations" / "a.xml").write_text(f"<annotation><filename>a.jpg</filename><size><width>64</width>"
                                                f"<height>64</height></size>{objects}</annotation>")
    (root / "ImageSets" / "Main" / "train.txt").write_text("a\n")
    plain = AugmentConfig(brightness=0, contrast=0, gamma=0, crop_prob=0, hflip=False)
    assert len(VOCDataset(root, "train", augment_cfg=plain)[0].boxes) == 1
    kept = VOCDataset(root, "train", augment_cfg=plain, train_difficult=True)[0]
    assert len(kept.boxes) == 2 and not kept.difficult.any()
    assert VOCDataset(root, "train")[0].difficult.tolist() == [False, True]    # evaluation keeps the flag

"""Assertions shared by the label-format tests (VIA, LabelMe)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from binpick_cli.formats.label_set import LabelSet, mask_of


def assert_same_instances(a: LabelSet, b: LabelSet, height: int, width: int) -> None:
    """Same images (by basename) with the same instances, in order: class, mask IoU >= 0.98,
    labelled keypoints within 0.01 px."""
    assert [Path(im["file_name"]).name for im in a.images] == [im["file_name"] for im in b.images]
    ia, ib = a.annotations_by_image(), b.annotations_by_image()
    for im_a, im_b in zip(a.images, b.images):
        xa, xb = ia[im_a["id"]], ib[im_b["id"]]
        assert len(xa) == len(xb)
        for p, q in zip(xa, xb):
            assert p["category_id"] == q["category_id"]
            ma, mb = mask_of(p["segmentation"], height, width), mask_of(q["segmentation"], height, width)
            assert (ma & mb).sum() / (ma | mb).sum() >= 0.98
            kp, kq = np.reshape(p["keypoints"], (-1, 3)), np.reshape(q["keypoints"], (-1, 3))
            assert np.array_equal(kp[:, 2] > 0, kq[:, 2] > 0)
            assert np.abs(kp[:, :2] - kq[:, :2]).max(initial=0) <= 0.01

"""Published figures the report prints beside a run's own: paper 000 (the multi-task network on USB
packs, a real dataset and a GPU), Tables 1, 3 and 4. They are the papers' numbers, not ours; the
report labels them so.
"""

from __future__ import annotations

# Table 1: per side of the USB pack; P, R, mAP50 for boxes, masks and keypoints (Ultralytics'
# keypoint OKS sigma 1/K, its default for non-human keypoints)
TABLE1 = {
    "usb_pack_back": {"label": "Back side of USB pack",
                      "bbox": {"P": 0.932, "R": 0.941, "mAP50": 0.937},
                      "segm": {"P": 0.872, "R": 0.882, "mAP50": 0.798},
                      "keypoints": {"P": 0.855, "R": 0.824, "mAP50": 0.892}},
    "usb_pack_front": {"label": "Front side of USB pack",
                       "bbox": {"P": 0.974, "R": 0.962, "mAP50": 0.971},
                       "segm": {"P": 0.870, "R": 0.861, "mAP50": 0.801},
                       "keypoints": {"P": 0.946, "R": 0.903, "mAP50": 0.960}},
}

# Table 2, row "Our method": the multi-task network over both sides
TABLE2_MULTI_TASK = {"bbox": {"P": 0.953, "R": 0.952, "mAP50": 0.954},
                     "segm": {"P": 0.871, "R": 0.872, "mAP50": 0.800},
                     "keypoints": {"P": 0.901, "R": 0.864, "mAP50": 0.926}}

# Table 3: processing time per image, ms (the paper's GPU)
TABLE3_MS = {"Segmentation + Keypoint": 4.4, "Our method": 2.7}

# Table 4: pose from predicted keypoints, mean ± std: normal orientation error (deg), translation
# error (mm)
TABLE4 = {
    "usb_pack_back": {"label": "Back side of USB pack", "normal_deg": (3.05, 0.62), "translation_mm": (3.7, 0.72)},
    "usb_pack_front": {"label": "Front side of USB pack", "normal_deg": (2.97, 0.81), "translation_mm": (3.2, 0.50)},
}

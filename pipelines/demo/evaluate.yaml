# evaluate parameters of the demo pipeline for predictions.json: box, mask and keypoint metrics
# (keys: `binpick evaluate DATASET predictions.json -o x --print-params`).
max_dets: 300            # a full bin holds more than COCO's 100

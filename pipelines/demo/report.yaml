# report parameters of the demo pipeline (keys: `binpick report RUN_DIR -o x --print-params`).
preview_images: 4
grasp_images: 4

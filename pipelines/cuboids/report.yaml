# report parameters of the cuboids pipeline (keys: `binpick report RUN_DIR -o x --print-params`).
preview_images: 4
grasp_images: 4

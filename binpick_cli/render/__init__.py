"""Scene building and rendering for render-dataset (pybullet DIRECT + TinyRenderer, headless)."""

"""The run report of `binpick report`: the page model and its HTML / Markdown renderings (page.py),
its plots (plots.py) and the published figures it sets our numbers beside (paper.py)."""

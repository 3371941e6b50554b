"""Torch modules, losses and pre/post-processing of the multi-task network (paper 000). No file IO,
no CLI: checkpoints are read and written by formats/checkpoint.py."""

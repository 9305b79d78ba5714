"""Sweeps and batch evaluation: a grid of configurations x sequences on Ray
(`fildslam sweep`, driver.py) and many estimate / ground-truth pairs in one table
(`fildslam eval-batch`, eval_batch.py)."""

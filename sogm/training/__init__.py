"""Training a SOGM network: `sogm.training.train.train` is the entry point.

setup.py builds a training process (config, data, network, optimiser); epoch.py runs an epoch's steps and closes
it with validation (validation.py) and checkpoints (checkpoint.py); sampling.py, data.py, step.py,
distributed.py and metrics_log.py are their parts; config_files.py reads settings files into a SOGMConfig.
"""

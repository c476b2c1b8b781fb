"""The paper's experiment: :mod:`.reproduce` trains OL / CL / CL+Diff models per seed, evaluates
them across eval H_steps and writes the tables, figures and claims (``rectify reproduce``);
:mod:`.config` holds its torch-free :class:`ReproduceConfig` and presets (``rectify reproduce --help``
is built from them); :mod:`.schedule` runs its independent trainings in parallel worker processes."""

"""Parameter search over a YAML search space: ``dancempc tune TUNE.yaml``, built on Optuna.

One job per module:

- :mod:`~dancempc.tune.spec` — the tuning spec (pydantic models, :func:`load_spec`);
- :mod:`~dancempc.tune.problem` — the spec's experiments loaded and checked, a trial's scoring;
- :mod:`~dancempc.tune.storage` — the ``--storage`` location (secrets hidden), the study created
  once;
- :mod:`~dancempc.tune.workers` — the worker processes and the trial bookkeeping;
- :mod:`~dancempc.tune.report` — trials.csv, best.yaml, summary.json, comparison.md, figures;
- :mod:`~dancempc.tune.run` — :func:`run_tune`, the whole job; :func:`run_tune_modes`, one study
  per corrector mode.

Constraints: with the TPE sampler they go to Optuna's constrained TPE; the random and grid
samplers do not look at objective values, so there the constraints only decide which trials may be
chosen as best. In every case the best trial is the best *feasible* one (every constraint value
<= 0); no penalty is added to the objective.
"""

from dancempc.tune.problem import Evaluation, TuneProblem, evaluate, prepare, score
from dancempc.tune.report import TuneResult, finalize, markdown_table, table_keys
from dancempc.tune.run import run_tune, run_tune_modes
from dancempc.tune.spec import (
    METRIC_NAMES,
    Constraint,
    ExperimentRef,
    ObjectiveSpec,
    ParamSpec,
    SamplerSpec,
    TuneSpec,
    TuneSpecError,
    load_spec,
    mode_specs,
)
from dancempc.tune.storage import (
    COUNTED_STATES,
    StorageLocation,
    TuneStorageError,
    count_trials,
    default_storage,
    open_storage,
    parse_storage,
)
from dancempc.tune.workers import WorkerFailure, raise_interrupted

__all__ = [
    "COUNTED_STATES",
    "METRIC_NAMES",
    "Constraint",
    "Evaluation",
    "ExperimentRef",
    "ObjectiveSpec",
    "ParamSpec",
    "SamplerSpec",
    "StorageLocation",
    "TuneProblem",
    "TuneResult",
    "TuneSpec",
    "TuneSpecError",
    "TuneStorageError",
    "WorkerFailure",
    "count_trials",
    "default_storage",
    "evaluate",
    "finalize",
    "load_spec",
    "mode_specs",
    "markdown_table",
    "open_storage",
    "parse_storage",
    "prepare",
    "raise_interrupted",
    "run_tune",
    "run_tune_modes",
    "score",
    "table_keys",
]

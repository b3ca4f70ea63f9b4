"""The algorithms, by name (``TrainConfig.algo``): each is one small object in its own module
that says which negatives it contrasts with and what loss it minimises (``base.Algorithm``).
Adding one to the package is a module here and a line in ``ALGORITHMS``.

One from outside the package needs no change here. ``algo`` names it by

1. a built-in's name (``ALGORITHMS``), else
2. the name of an entry point in the group ``preforl.algorithms`` of an installed package
   (``[project.entry-points."preforl.algorithms"]`` ``myalgo = "my_pkg.my_module:MyAlgo"`` in
   its pyproject.toml, then ``--algo myalgo``), else
3. its import path ``module:Class`` (``--algo my_pkg.my_module:MyAlgo``, the module importable
   from sys.path: installed, or its folder on PYTHONPATH),

tried in that order. The class must derive from ``Algorithm``; a bad reference is one
``ConfigError`` naming it and the fix. A sweep's Ray workers resolve the same string again,
so on a cluster the package must be installed on every node.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import inspect
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path
from typing import Any

from preforl.algorithms.base import Algorithm, StepTerms
from preforl.algorithms.bc import Bc
from preforl.algorithms.cpl import Cpl
from preforl.algorithms.preforl import Preforl
from preforl.errors import ConfigError

__all__ = ["ALGORITHMS", "ENTRY_POINT_GROUP", "Algorithm", "StepTerms", "get_algorithm",
           "hyperparameters", "provenance"]

ALGORITHMS: dict[str, Algorithm] = {algorithm.name: algorithm for algorithm in (
    Preforl(), Bc(), Cpl())}
ENTRY_POINT_GROUP = "preforl.algorithms"
# the kinds of default an algorithm's own hyperparameter may have (what --set parses to)
_KINDS = (bool, int, float, str)


def get_algorithm(name: str) -> Algorithm:
    """The algorithm ``name`` refers to (see the module's docstring), resolved once per
    process."""
    return ALGORITHMS[name] if name in ALGORITHMS else _resolve(name)


def hyperparameters(algorithm: Algorithm) -> tuple[dataclasses.Field[Any], ...]:
    """The fields of the algorithm's own ``Hyperparameters`` (none for the built-ins)."""
    declared = algorithm.Hyperparameters
    return dataclasses.fields(declared) if declared is not None else ()


def provenance(name: str) -> dict[str, str]:
    """What a run of ``algo=name`` ran, for its record: ``algo_path``, the class's import path
    (``module:Class``), and ``algo_digest``, the first 16 hex digits of the sha256 of the
    class's source file, so an edited module (or another version of its package) shows as
    another digest. Only that file is hashed, not the modules it imports."""
    cls = type(get_algorithm(name))
    try:
        source = inspect.getsourcefile(cls)
    except TypeError:  # defined where there is no file (an interactive session)
        source = None
    return {"algo_path": f"{cls.__module__}:{cls.__qualname__}",
            "algo_digest": hashlib.sha256(Path(source).read_bytes()).hexdigest()[:16]
            if source else "unknown"}


@functools.cache
def _resolve(name: str) -> Algorithm:
    entry = _entry_point(name)
    if entry is not None:
        try:
            found = entry.load()
        except Exception as error:  # whatever its import raises: the package is broken
            package = entry.dist.name if entry.dist else "?"
            raise ConfigError(
                f"algo {name!r}: the entry point {name} = {entry.value} (group "
                f"{ENTRY_POINT_GROUP}, package {package}) cannot be loaded ({_one_line(error)}); "
                f"reinstall {package}, or fix the entry point in its metadata") from None
        return _checked(found, f"{name!r} (entry point {entry.value})")
    module_name, colon, qualname = name.partition(":")
    if not colon or not module_name or not qualname:
        installed = ", ".join(sorted({e.name for e in entry_points(group=ENTRY_POINT_GROUP)}))
        raise ConfigError(
            f"unknown algo {name}; valid: {', '.join(ALGORITHMS)}, an installed algorithm's "
            f"entry-point name (group {ENTRY_POINT_GROUP}: {installed or 'none installed'}) or "
            f"an import path MODULE:CLASS")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name is not None and f"{module_name}.".startswith(f"{error.name}."):
            raise ConfigError(
                f"algo {name!r}: no module named {error.name!r}; install the package that "
                f"provides {module_name}, or put the folder it is in on PYTHONPATH") from None
        raise ConfigError(f"algo {name!r}: importing {module_name} failed ({_one_line(error)}); "
                          f"install what it imports") from None
    except Exception as error:  # the module's own code raised
        raise ConfigError(f"algo {name!r}: importing {module_name} raised {_one_line(error)}; "
                          f"fix the module") from None
    found = module
    for part in qualname.split("."):
        found = getattr(found, part, None)
        if found is None:
            classes = sorted(n for n, v in vars(module).items() if inspect.isclass(v)
                             and issubclass(v, Algorithm) and v.__module__ == module_name)
            raise ConfigError(
                f"algo {name!r}: module {module_name} has no {qualname} (the Algorithm "
                f"subclasses it defines: {', '.join(classes) or 'none'}); check the name after "
                f"the colon")
    return _checked(found, repr(name))


def _entry_point(name: str) -> EntryPoint | None:
    return next(iter(entry_points(group=ENTRY_POINT_GROUP, name=name)), None)


def _checked(found: Any, reference: str) -> Algorithm:
    """An instance of ``found``, once it is known to be a usable ``Algorithm`` class."""
    if not (inspect.isclass(found) and issubclass(found, Algorithm)):
        raise ConfigError(f"algo {reference} is {_kind(found)}, not a subclass of "
                          f"preforl.algorithms.Algorithm; derive the class from it")
    if inspect.isabstract(found):
        missing = ", ".join(sorted(found.__abstractmethods__))
        raise ConfigError(f"algo {reference}: {found.__qualname__} does not define {missing}; "
                          f"an Algorithm needs both negatives and loss")
    _check_hyperparameters(found, reference)
    try:
        return found()
    except Exception as error:  # the class's own code raised
        raise ConfigError(f"algo {reference}: {found.__qualname__}() raised "
                          f"{_one_line(error)}; an algorithm is built with no arguments") from None


def _check_hyperparameters(cls: type[Algorithm], reference: str) -> None:
    """The declaration of ``cls.Hyperparameters`` (``Algorithm``'s docstring), and no name
    TrainConfig has: the algorithm's names share ``--set`` and the MLflow params with its."""
    from preforl.config import TrainConfig

    declared = cls.Hyperparameters
    if declared is None:
        return
    where = f"algo {reference}: {cls.__qualname__}.Hyperparameters"
    params = vars(declared).get("__dataclass_params__")  # set by @dataclass
    if not (dataclasses.is_dataclass(declared) and params is not None and params.frozen):
        raise ConfigError(f"{where} must be a frozen dataclass; decorate it with "
                          f"@dataclass(frozen=True)")
    for entry in dataclasses.fields(declared):
        if not isinstance(entry.default, _KINDS):
            raise ConfigError(f"{where}: {entry.name} needs a default of type bool, int, float "
                              f"or str (its --set type), e.g. {entry.name}: float = "
                              f"field(default=1.0, metadata={{'help': '...'}})")
    clash = sorted({f.name for f in dataclasses.fields(declared)}
                   & {f.name for f in dataclasses.fields(TrainConfig)})
    if clash:
        raise ConfigError(f"{where} declares {', '.join(clash)}, which TrainConfig has already "
                          f"(a --set name and MLflow param each); rename it in the algorithm")


def _kind(found: Any) -> str:
    return f"the class {found.__qualname__}" if inspect.isclass(found) else f"a {type(found).__name__}"


def _one_line(error: BaseException) -> str:
    """An exception as ``Type: message`` on one line (a command-line error is one line)."""
    return " ".join(f"{type(error).__name__}: {error}".split())

"""The plan -> notebook boundary, typed: each notebook's parameters, read off its own `parameters` cell (the one
place they are written), and the check every task's parameters pass before papermill injects them, and again
inside the notebook after they were injected. Papermill itself accepts any name and any value (a misspelled
parameter only warns, and the notebook runs on its default), so a plan's typo or a value of the wrong kind
is an error naming the field and what is allowed instead."""

from __future__ import annotations

import ast
import collections.abc
import dataclasses
import functools
from pathlib import Path

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
_PARAMETERS_CELL = '# %% tags=["parameters"]'


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One notebook parameter: its name, its default (the value the cell assigns) and that value's kind."""

    name: str
    default: object
    kind: type
    """bool, int, float, str, list or dict: the kind a given value must have (an int passes for a float)."""
    comment: str = ""
    """The cell's comment on it (its documentation)."""

    def accepts(self, value) -> bool:
        if self.kind is float:
            return isinstance(value, int | float) and not isinstance(value, bool)
        if self.kind is int:
            return isinstance(value, int) and not isinstance(value, bool)
        return isinstance(value, self.kind)


def parse(source: str) -> dict[str, Parameter]:
    """The parameters of a jupytext percent-format source: the literal assignments of its parameters cell."""
    lines = source.splitlines()
    if _PARAMETERS_CELL not in lines:
        raise ValueError(f"no parameters cell ({_PARAMETERS_CELL!r})")
    start = lines.index(_PARAMETERS_CELL) + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("# %%")), len(lines))
    cell = lines[start:end]
    out = {}
    for node in ast.parse("\n".join(cell)).body:
        if not (isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name)):
            raise ValueError(f"line {node.lineno} of the parameters cell is not `name = literal`")
        name = node.targets[0].id
        try:
            default = ast.literal_eval(node.value)
        except ValueError:
            raise ValueError(f"line {node.lineno} of the parameters cell: {name} is not a literal") from None
        comment = cell[node.lineno - 1].partition("#")[2].strip() if "#" in cell[node.lineno - 1] else ""
        out[name] = Parameter(name, default, type(default), comment)
    return out


@functools.cache
def parameters(notebook: str) -> dict[str, Parameter]:
    """notebook (a stem under notebooks/) -> its parameters, in the cell's order."""
    path = NOTEBOOKS / f"{notebook}.py"
    if not path.exists():
        raise ValueError(f"notebook={notebook!r}; allowed values: {sorted(p.stem for p in NOTEBOOKS.glob('*.py'))}")
    return parse(path.read_text())


def check(notebook: str, params: dict) -> dict:
    """params, if every name is one of the notebook's parameters and every value of its kind; otherwise a
    ValueError naming the field and what is allowed. Returns params unchanged."""
    known = parameters(notebook)
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise ValueError(f"{notebook} notebook: unknown parameter(s) {unknown}; allowed: {list(known)}")
    for name, value in params.items():
        p = known[name]
        if not p.accepts(value):
            raise ValueError(
                f"{notebook} notebook: {name}={value!r} is a {type(value).__name__}; allowed: a {p.kind.__name__}"
                f" (default {p.default!r}{': ' + p.comment if p.comment else ''})"
            )
    return params


class TaskParams(collections.abc.Mapping):
    """One task's parameters for its notebook, typed and immutable: built only from names the notebook's
    parameters cell has and values of their kinds (else a ValueError naming the field), read as attributes
    (`p.seed`) or as a mapping (what papermill injects: `dict(p)`); the values a task gives, nothing filled in.
    A plan's Task holds one, and the notebook reads the injected values back into one (read_back)."""

    __slots__ = ("notebook", "_values")

    def __init__(self, notebook: str, values: collections.abc.Mapping = (), **more):
        given = {**dict(values), **more}
        check(notebook, given)
        object.__setattr__(self, "notebook", notebook)
        object.__setattr__(self, "_values", given)

    def __getitem__(self, name: str):
        return self._values[name]

    def __iter__(self):
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __getattr__(self, name: str):
        try:
            return self._values[name]
        except KeyError:
            allowed = list(parameters(object.__getattribute__(self, "notebook")))
            raise AttributeError(f"{self.notebook} notebook: no parameter {name!r}; allowed: {allowed}") from None

    def __setattr__(self, name, value):
        raise dataclasses.FrozenInstanceError(f"TaskParams are immutable: use .replace({name}=...)")

    def __eq__(self, other) -> bool:
        return dict(self) == dict(other) if isinstance(other, collections.abc.Mapping) else NotImplemented

    def __hash__(self):
        return None  # values may be lists or dicts

    def __repr__(self) -> str:
        return f"TaskParams({self.notebook!r}, {self._values!r})"

    def replace(self, **changes) -> TaskParams:
        """A copy with these values changed (checked as the original was)."""
        return TaskParams(self.notebook, {**self._values, **changes})


def read_back(notebook: str, namespace: dict) -> TaskParams:
    """Inside a notebook, after papermill injected its values: every parameter still of its kind, returned as
    the notebook's typed record (every parameter, injected or default)."""
    return TaskParams(notebook, {name: namespace[name] for name in parameters(notebook)})

"""Named fields packed into one flat vector: the OCP's parameters and the blocks of its decisions and
constraints are addressed by name (``layout.indices("slack")[j, r, BELOW]``), never by offsets
computed by hand."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FieldSpec:
    """One named field: its shape (row-major in the vector) and, for decisions, its bounds."""

    name: str
    shape: tuple[int, ...]
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=int))


class Layout:
    """Fields one after another in a vector, each row-major in its shape."""

    def __init__(self, fields: list[FieldSpec] | None = None):
        self._fields: dict[str, FieldSpec] = {}
        self._start: dict[str, int] = {}
        self.size = 0
        for spec in fields or []:
            self.add(spec.name, spec.shape, spec.lower, spec.upper)

    def add(self, name: str, shape: tuple[int, ...] | int, lower=None, upper=None) -> None:
        """Append a field; ``lower``/``upper`` (broadcast to its shape) are its bounds when it is a decision."""
        if name in self._fields:
            raise ValueError(f"field {name!r} declared twice")
        shape = (shape,) if isinstance(shape, int) else tuple(int(n) for n in shape)
        bounds = [None if b is None else np.broadcast_to(np.asarray(b, float), shape) for b in (lower, upper)]
        self._fields[name] = FieldSpec(name, shape, *bounds)
        self._start[name] = self.size
        self.size += self._fields[name].size

    def __contains__(self, name: str) -> bool:
        return name in self._fields

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._fields)

    def shape(self, name: str) -> tuple[int, ...]:
        return self._spec(name).shape

    def slice(self, name: str) -> slice:
        spec = self._spec(name)
        return slice(self._start[name], self._start[name] + spec.size)

    def indices(self, name: str) -> np.ndarray:
        """The positions of a field's entries in the vector, in the field's shape."""
        sl = self.slice(name)
        return np.arange(sl.start, sl.stop).reshape(self.shape(name))

    def view(self, array: np.ndarray, name: str) -> np.ndarray:
        """A field of ``array`` (whose last axis is this layout), in its shape after the leading axes."""
        array = np.asarray(array)
        return array[..., self.slice(name)].reshape(array.shape[:-1] + self.shape(name))

    def pack(self, values: dict[str, np.ndarray]) -> np.ndarray:
        """The vector of every field's values (each given in its shape or flat)."""
        missing = [name for name in self._fields if name not in values]
        if missing or len(values) != len(self._fields):
            raise ValueError(f"values for {sorted(values)} do not match the fields {list(self._fields)}")
        parts = []
        for name, spec in self._fields.items():
            value = np.asarray(values[name], float)
            if value.size != spec.size:
                raise ValueError(f"field {name!r} has {value.size} entries, its shape {spec.shape} needs {spec.size}")
            parts.append(value.reshape(-1))
        return np.concatenate(parts) if parts else np.zeros(0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The vector's lower and upper bounds (fields without bounds: unbounded)."""
        lower, upper = np.full(self.size, -np.inf), np.full(self.size, np.inf)
        for name, spec in self._fields.items():
            sl = self.slice(name)
            if spec.lower is not None:
                lower[sl] = spec.lower.ravel()
            if spec.upper is not None:
                upper[sl] = spec.upper.ravel()
        return lower, upper

    def _spec(self, name: str) -> FieldSpec:
        try:
            return self._fields[name]
        except KeyError:
            raise KeyError(f"no field {name!r} (known: {', '.join(self._fields)})") from None


class ConstraintRows:
    """Constraint rows collected by name as they are declared: the expressions in order, their bounds,
    and each name's row positions (so a reader finds the comfort rows without counting)."""

    def __init__(self):
        self.expressions: list = []
        self.lower: list[float] = []
        self.upper: list[float] = []
        self._rows: dict[str, list[int]] = {}
        self.n_rows = 0

    def add(self, name: str, expressions: list, lower: float, upper: float) -> None:
        """Rows ``lower <= e <= upper`` for each expression ``e`` (a scalar or a column, one row an entry)."""
        rows = self._rows.setdefault(name, [])
        for expression in expressions:
            n = int(expression.numel()) if hasattr(expression, "numel") else 1
            rows.extend(range(self.n_rows, self.n_rows + n))
            self.expressions.append(expression)
            self.lower += [lower] * n
            self.upper += [upper] * n
            self.n_rows += n

    def rows(self, name: str) -> np.ndarray:
        try:
            return np.array(self._rows[name], int)
        except KeyError:
            raise KeyError(f"no constraint {name!r} (known: {', '.join(self._rows)})") from None

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._rows)

    def __len__(self) -> int:
        return self.n_rows

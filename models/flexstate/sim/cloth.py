"""A rectangular cloth as a particle grid, integrated with small-step XPBD.

Position-based dynamics (Müller et al. 2007) in its extended form XPBD (Macklin et al.
2016), with the "small steps" schedule (Macklin et al. 2019): many substeps per frame and
one constraint pass per substep, which converges better than many iterations on one step.

Constraints are distances between particles: stretch (grid neighbours), shear (diagonals)
and bending (neighbours two apart). Stretch constraints are stiff when stretched and soft
when compressed, so the cloth buckles instead of pushing back like a rod. Each family is
split into *colour groups* in which no two constraints share a particle; on a grid every
group is a pair of strided slices of the ``(ny, nx, 3)`` position array, so a whole group
is projected in place with basic numpy slicing and equals sequential Gauss-Seidel within
the group. The soft bending constraints are one Jacobi sweep per direction instead. Long-range tethers (Kim et al. 2012) to the held rim keep the hanging cloth from
stretching under the robot's accelerations, which one pass a substep could not propagate.

Forces: gravity, quadratic air drag on the velocity normal to the cloth (thin cloth is
drag-dominated face-on and nearly drag-free edge-on), a small tangential drag, and linear
velocity damping. Pinned particles have inverse mass 0 and are moved kinematically.

Particle ``(i, j)`` (row ``i`` from the held rim, column ``j``) has flat index ``i * nx + j``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["GRAVITY", "ClothMaterial", "ConstraintGroup", "Cloth", "grid_constraints", "grid_normals"]

GRAVITY = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True, kw_only=True)
class ClothMaterial:
    """Physical parameters. Compliances are XPBD compliances (inverse stiffness)."""

    mass: float = 0.012                  # whole cloth, kg (thin cloth ~ 100 g/m^2)
    stretch_compliance: float = 1e-7     # near-inextensible
    compression_compliance: float = 0.1  # buckles easily
    shear_compliance: float = 1e-3
    bend_compliance: float = 0.4         # thin cloth bends easily
    drag_normal: float = 0.7             # 0.5 * rho_air * C_d, kg/m^3 (quadratic normal drag)
    drag_tangent: float = 0.05           # linear tangential drag, 1/s
    damping: float = 1.0                 # linear velocity damping, 1/s


Slice2 = tuple[slice, slice]


@dataclass(frozen=True)
class ConstraintGroup:
    """Distance constraints between grid particles ``P[sa]`` and ``P[sb]`` (equal-shape
    strided slices). In a stretch or shear group no two constraints share a particle; a
    bend group is one Jacobi sweep (see ``grid_constraints``)."""

    sa: Slice2
    sb: Slice2
    rest: np.ndarray       # rest lengths, shape of the slices, m
    compliance: float      # when stretched (C > 0)
    compression: float     # when compressed (C < 0)
    family: str            # "stretch" | "shear" | "bend"

    def indices(self, nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
        """Flat particle indices ``(a, b)`` of the group's constraints."""
        flat = np.arange(nx * ny).reshape(ny, nx)
        return flat[self.sa].ravel(), flat[self.sb].ravel()


def _axis_slices(n: int, d: int, step: int, start: int) -> tuple[slice, slice]:
    """Slices of ``a`` and ``b = a + d`` along one axis, ``a`` on ``start, start+step, ...``."""
    if d >= 0:
        return slice(start, n - d, step), slice(start + d, n, step)
    return slice(start - d, n, step), slice(start, n + d, step)


def grid_constraints(rest_grid: np.ndarray, material: ClothMaterial) -> list[ConstraintGroup]:
    """The colour groups of stretch, shear and bending constraints of a grid.

    ``rest_grid`` is the flat cloth, ``(ny, nx, 3)``; rest lengths are measured on it. The
    order is the projection order: the stiff stretch constraints last, so a substep ends as
    close to inextensible as possible.
    """
    ny, nx, _ = rest_grid.shape
    # (di, dj, family, step_i, step_j, number of colours along the stepped axis)
    specs = [
        # Bending is soft, so its constraints are projected all at once (Jacobi: the
        # slices overlap and a particle sums the corrections of both its neighbours).
        (0, 2, "bend", 1, 1, 1),
        (2, 0, "bend", 1, 1, 1),
        (1, 1, "shear", 2, 1, 2),
        (1, -1, "shear", 2, 1, 2),
        (0, 1, "stretch", 1, 2, 2),
        (1, 0, "stretch", 2, 1, 2),
    ]
    compliance = {  # (stretched, compressed)
        "stretch": (material.stretch_compliance, material.compression_compliance),
        "shear": (material.shear_compliance, material.compression_compliance),
        "bend": (material.bend_compliance, material.bend_compliance),
    }
    groups: list[ConstraintGroup] = []
    for di, dj, family, si, sj, colours in specs:
        for colour in range(colours):
            ia, ib = _axis_slices(ny, di, si, colour if si > 1 else 0)
            ja, jb = _axis_slices(nx, dj, sj, colour if sj > 1 else 0)
            a, b = rest_grid[ia, ja], rest_grid[ib, jb]
            if a.size == 0:
                continue
            rest = np.linalg.norm(b - a, axis=-1)
            groups.append(ConstraintGroup((ia, ja), (ib, jb), rest, *compliance[family], family))
    return groups


def grid_normals(grid: np.ndarray) -> np.ndarray:
    """Unit normals ``(ny, nx, 3)`` of a ``(ny, nx, 3)`` grid (central differences inside,
    one-sided at the border)."""
    du = np.empty_like(grid)
    du[:, 1:-1] = grid[:, 2:] - grid[:, :-2]
    du[:, 0] = grid[:, 1] - grid[:, 0]
    du[:, -1] = grid[:, -1] - grid[:, -2]
    dv = np.empty_like(grid)
    dv[1:-1] = grid[2:] - grid[:-2]
    dv[0] = grid[1] - grid[0]
    dv[-1] = grid[-1] - grid[-2]
    n = np.cross(du, dv)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


@dataclass
class Cloth:
    """A ``ny x nx`` particle grid of size ``width x height``.

    Build with :meth:`hanging`; advance with :meth:`step`. ``x`` and ``v`` are ``(N, 3)``.
    """

    nx: int
    ny: int
    width: float
    height: float
    material: ClothMaterial
    x: np.ndarray
    v: np.ndarray
    inv_mass: np.ndarray
    groups: list[ConstraintGroup]
    pinned: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tether_rest: np.ndarray | None = None       # (ny-1, nx) longest distance to the top rim
    _terms: list = field(default_factory=list, repr=False)
    _terms_key: tuple | None = field(default=None, repr=False)

    @classmethod
    def hanging(
        cls, *, nx: int, ny: int, width: float, height: float, material: ClothMaterial,
        origin: np.ndarray | None = None,
    ) -> Cloth:
        """A flat cloth hanging straight down in the x-z plane, its top rim centred on
        ``origin``. Rest lengths are those of this flat state."""
        if nx < 3 or ny < 3:
            raise ValueError(f"cloth grid {ny}x{nx}: need at least 3 particles each way")
        origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
        u = np.linspace(-width / 2, width / 2, nx)
        w = np.linspace(0.0, -height, ny)
        zz, xx = np.meshgrid(w, u, indexing="ij")
        x = np.stack([xx.ravel(), np.zeros(nx * ny), zz.ravel()], axis=1) + origin
        n = nx * ny
        return cls(
            nx=nx, ny=ny, width=width, height=height, material=material,
            x=x, v=np.zeros_like(x), inv_mass=np.full(n, n / material.mass),
            groups=grid_constraints(x.reshape(ny, nx, 3), material),
        )

    # -- pinning and tethers ---------------------------------------------------------------
    def pin(self, indices: np.ndarray) -> None:
        """Make ``indices`` kinematic (inverse mass 0). ``pinned`` stays sorted; the targets
        passed to :meth:`step` follow that order."""
        self.pinned = np.unique(np.concatenate([self.pinned, np.asarray(indices, dtype=np.int64)]))
        self.inv_mass[self.pinned] = 0.0
        self.v[self.pinned] = 0.0

    def add_tethers(self, slack: float = 0.01) -> None:
        """Tether every particle to the top-rim particle of its column: at most its rest
        distance down the column times ``1 + slack`` away. Needs the top rim pinned."""
        ds = self.height / (self.ny - 1)
        rows = np.arange(1, self.ny, dtype=np.float64)[:, None] * np.ones((1, self.nx))
        self.tether_rest = rows * ds * (1.0 + slack)

    # -- geometry --------------------------------------------------------------------------
    def grid(self) -> np.ndarray:
        """Positions as ``(ny, nx, 3)`` (a view)."""
        return self.x.reshape(self.ny, self.nx, 3)

    def normals(self) -> np.ndarray:
        """Unit vertex normals ``(N, 3)``."""
        return grid_normals(self.grid()).reshape(-1, 3)

    def masses(self) -> np.ndarray:
        return np.full(self.nx * self.ny, self.material.mass / (self.nx * self.ny))

    def kinetic_energy(self) -> float:
        free = self.inv_mass > 0
        return float(0.5 * np.sum(self.masses()[free] * np.sum(self.v[free] ** 2, axis=1)))

    def potential_energy(self) -> float:
        free = self.inv_mass > 0
        return float(np.sum(self.masses()[free] * -GRAVITY[2] * self.x[free, 2]))

    def strain(self, family: str = "stretch") -> np.ndarray:
        """Relative length error ``(|d| - rest) / rest`` of every constraint of a family."""
        g3 = self.grid()
        out = [
            ((np.linalg.norm(g3[g.sb] - g3[g.sa], axis=-1) - g.rest) / g.rest).ravel()
            for g in self.groups if g.family == family
        ]
        return np.concatenate(out) if out else np.zeros(0)

    # -- dynamics --------------------------------------------------------------------------
    def external_acceleration(self) -> np.ndarray:
        """Gravity plus air drag, ``(N, 3)``, for still air."""
        m = self.material
        n = self.normals()
        vn = np.sum(self.v * n, axis=1, keepdims=True)
        # 0.5 rho C_d A |v_n| v_n / m_particle, with A / m_particle = area / mass.
        k = m.drag_normal * self.width * self.height / m.mass
        return GRAVITY - k * np.abs(vn) * vn * n - m.drag_tangent * (self.v - vn * n)

    def _solver_terms(self, dt: float) -> list[tuple]:
        """Per group: inverse masses (as ``(..., 1)`` arrays) and the XPBD factors
        1 / (w_a + w_b + alpha / dt^2) stretched and compressed; cached per dt and pin set."""
        key = (dt, tuple(self.pinned.tolist()))
        if self._terms_key != key:
            dt2 = dt * dt
            w = self.inv_mass.reshape(self.ny, self.nx)
            terms = []
            for g in self.groups:
                wa, wb = w[g.sa], w[g.sb]
                k_stretch = 1.0 / (wa + wb + g.compliance / dt2)
                k_compress = (None if g.compression == g.compliance
                              else 1.0 / (wa + wb + g.compression / dt2))
                terms.append((g, wa[..., None], wb[..., None], k_stretch, k_compress))
            self._terms, self._terms_key = terms, key
        return self._terms

    def step(self, dt: float, pinned_positions: np.ndarray | None = None,
             accel: np.ndarray | None = None) -> None:
        """One XPBD substep of length ``dt``.

        ``pinned_positions`` (``(len(pinned), 3)``, in ``pinned`` order) is where the
        kinematic particles are at the end of the substep (default: where they are).
        ``accel`` (``(N, 3)``) replaces :meth:`external_acceleration`, e.g. to evaluate
        the drag once per frame instead of once per substep.
        """
        a = self.external_acceleration() if accel is None else accel
        free = self.inv_mass > 0
        self.v[free] += a[free] * dt
        self.v *= np.exp(-self.material.damping * dt)
        p = self.x + self.v * dt
        if len(self.pinned):
            p[self.pinned] = self.x[self.pinned] if pinned_positions is None else pinned_positions
        grid = p.reshape(self.ny, self.nx, 3)
        for g, wa, wb, k_stretch, k_compress in self._solver_terms(dt):
            pa, pb = grid[g.sa], grid[g.sb]          # views into p
            d = pb - pa                               # a copy: safe when the views overlap
            length = np.sqrt(np.einsum("...k,...k->...", d, d))
            c = length - g.rest
            k = k_stretch if k_compress is None else np.where(c > 0, k_stretch, k_compress)
            # One XPBD iteration from lambda = 0: dlambda = -C / (w_a + w_b + alpha / dt^2).
            corr = d * (c * k / np.maximum(length, 1e-12))[..., None]
            pa += wa * corr
            pb -= wb * corr
        if self.tether_rest is not None:
            d = grid[1:] - grid[:1]
            length = np.sqrt(np.einsum("...k,...k->...", d, d))
            over = np.maximum(length - self.tether_rest, 0.0)
            # The anchors are pinned, so only the tethered particle moves.
            move = (self.inv_mass.reshape(self.ny, self.nx)[1:] > 0) * over / np.maximum(length, 1e-12)
            grid[1:] -= d * move[..., None]
        # Pinned particles get their kinematic velocity, which drag and damping ignore.
        self.v = (p - self.x) / dt
        self.x = p

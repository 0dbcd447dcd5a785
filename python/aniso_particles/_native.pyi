# Type stubs of the compiled module (the documented API is in __init__.py).
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

class AnisoError(ValueError):
    particle: Optional[int]

def derive(
    points: F64, values: F64, ops: str, order: int, tensors: Optional[F64] = ..., metric: Optional[F64] = ..., support: Optional[int] = ...
) -> Tuple[List[str], List[F64]]: ...
def stencils(
    points: F64, ops: str, order: int, tensors: Optional[F64] = ..., metric: Optional[F64] = ..., support: Optional[int] = ...
) -> List[Tuple[str, I64, I64, F64]]: ...
def organize(
    points: F64,
    values: F64,
    dmax: float,
    dmin: float,
    monitor: str,
    minimizer: str,
    tolerance: Optional[float],
    domain: Optional[F64],
    periodic: bool,
    seed: int,
    max_anisotropy: float,
    max_particles: Optional[int],
    max_outer: Optional[int],
) -> Dict[str, Any]: ...
def read_sol(path: str, dim: int) -> F64: ...
def write_sol(path: str, metrics: F64) -> None: ...
def read_mesh_vertices(path: str, dim: int) -> F64: ...
def write_mesh_vertices(path: str, points: F64) -> None: ...
def metric_for(path: str, points: F64) -> F64: ...
def write_vtp(path: str, points: F64, tensors: F64) -> None: ...
def convert_tensors(tensors: F64, from_metric: bool) -> F64: ...

"""Build discrete-time LTI plants as standard FMI 2.0 / FMI 3.0 Co-Simulation FMUs.

The plant is::

    x(k+1) = A x(k) + B u(k)
    y(k)   = C x(k) + D u(k)        sample period Ts

with ``n`` states, ``m`` inputs (``m`` may be 0, e.g. an exosystem/leader) and ``p`` outputs.
The C sources in ``bipform/fmus/c`` are compiled per plant with the dimensions, the default
parameter values and the instantiation token in a generated ``plant_config.h``; the matrices
are also declared as parameter start values in ``modelDescription.xml`` and can be changed
after instantiation and before ``exitInitializationMode``.

Variables (how a master finds them by name)
-------------------------------------------
FMI 2.0 (all ``Real``, ``variableNamingConvention="structured"``, value reference = flat
index, in this order; 1-based, row-major names)::

    Ts                      vr 0                      parameter, fixed
    A[i,j]                  1 + (i-1)*n + (j-1)       parameter, fixed
    B[i,l], C[j,i], D[j,l]  following blocks          parameter, fixed (B, D absent if m=0)
    x0[i]                   following block           parameter, fixed
    u[l]                    following block           input, discrete, start 0
    y[j]                    following block           output, discrete (C x + D u)
    x[i]                    following block           output, discrete (the state x(k))

FMI 3.0 (``Float64`` arrays, one value reference each)::

    time 0, Ts 1, A 2, B 3, C 4, D 5, x0 6, u 7, y 8, x 9    (B, D, u absent if m=0)

:func:`plant_layout` returns these value references without reading an FMU.

Semantics
---------
* ``y`` is computed when it is read, so after ``set(u)`` a ``get(y)`` returns ``C x + D u``
  with the new ``u`` (direct feedthrough where ``D != 0``); ``x`` reads the current state x(k).
* ``doStep(t, h)``: ``t`` must equal the internal time ``start + k*Ts`` and ``h`` a positive
  integer multiple of ``Ts`` (relative tolerance 1e-9); the FMU then takes ``h/Ts`` samples with
  ``u`` held. Otherwise it returns ``fmi2Error``/``fmi3Error`` and logs why; the state is left
  unchanged.
* ModelStructure: ``y[j]`` depends on ``u[l]`` exactly where ``D[j,l] != 0`` at build time (FMI 3:
  ``y`` depends on ``u`` iff ``D`` has a nonzero); ``x`` depends on no input.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import re
import shlex
import shutil
import subprocess
import tempfile
import threading
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Union
from xml.sax.saxutils import quoteattr

import numpy as np

from ..errors import BipformError

__all__ = [
    "FmuBuildError",
    "PlantLayout",
    "build_batch_library",
    "build_plant_fmu",
    "compile_count",
    "default_cache_dir",
    "fmu_sha256",
    "plant_fmu_key",
    "plant_layout",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Bump when the generated XML, zip layout or compile flags change (invalidates caches).
BUILDER_VERSION = "1"

C_SOURCE_DIR = pathlib.Path(__file__).resolve().parent / "c"
_COMMON_SOURCES = ("plant_model.c", "plant_common.c")
_HEADERS = ("plant_model.h", "plant_common.h")
_GLUE = {2: "fmi2_functions.c", 3: "fmi3_functions.c"}
#: The batched stepper of :class:`~bipform.orchestrator.plants.fmu.PlantBatch` and the FMI headers
#: it includes (from fmpy).
BATCH_SOURCE = pathlib.Path(__file__).resolve().parent / "batch.c"
_BATCH_HEADERS = (
    "fmi2FunctionTypes.h",
    "fmi2TypesPlatform.h",
    "fmi3FunctionTypes.h",
    "fmi3PlatformTypes.h",
)
_COMPILE_FLAGS = (
    "-std=c99",
    "-O2",
    "-fPIC",
    "-shared",
    "-fvisibility=hidden",
    "-ffp-contract=off",
)
_MODEL_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,63}")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_COMPILE_TIMEOUT_S = 300.0

_compile_lock = threading.Lock()
_compilations = 0


class FmuBuildError(BipformError, RuntimeError):
    """Building an FMU failed: no usable C compiler, or the compiler reported an error.

    The message contains the compiler command and its stderr.
    """


# --------------------------------------------------------------------------------------------
# public helpers
# --------------------------------------------------------------------------------------------


def compile_count() -> int:
    """Number of C compilations :func:`build_plant_fmu` and :func:`build_batch_library` have
    run in this process.

    A cache hit does not compile, so tests can assert that an identical second build left this
    counter unchanged.
    """
    return _compilations


def default_cache_dir() -> pathlib.Path:
    """Cache directory used when ``build_plant_fmu(cache_dir=None)``.

    ``$BIPFORM_FMU_CACHE`` if set and non-empty, else ``~/.cache/bipform/fmus``.
    """
    env = os.environ.get("BIPFORM_FMU_CACHE")
    if env:
        return pathlib.Path(env).expanduser()
    return pathlib.Path.home() / ".cache" / "bipform" / "fmus"


def fmu_sha256(path: PathLike) -> str:
    """SHA-256 (hex) of the file at ``path``, e.g. to record which FMU a run used."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass(frozen=True)
class PlantLayout:
    """Value references of a plant FMU's variables.

    For FMI 2 every field holds one value reference per scalar, in row-major order (so
    ``layout.u[l-1]`` is ``u[l]`` and ``layout.A[(i-1)*n + (j-1)]`` is ``A[i,j]``). For FMI 3 each
    field holds the single value reference of the array variable (``()`` if it does not exist,
    e.g. ``u``, ``B`` and ``D`` when ``m == 0``), and ``time`` is the independent variable.
    """

    fmi_version: int
    n: int
    m: int
    p: int
    Ts: tuple[int, ...]
    A: tuple[int, ...]
    B: tuple[int, ...]
    C: tuple[int, ...]
    D: tuple[int, ...]
    x0: tuple[int, ...]
    u: tuple[int, ...]
    y: tuple[int, ...]
    x: tuple[int, ...]
    time: tuple[int, ...] = ()


def plant_layout(n: int, m: int, p: int, fmi_version: int = 2) -> PlantLayout:
    """Value references used by :func:`build_plant_fmu` for an (n, m, p) plant.

    Parameters
    ----------
    n, m, p : int
        Number of states (>= 1), inputs (>= 0) and outputs (>= 1).
    fmi_version : int
        2 or 3.

    Returns
    -------
    PlantLayout
    """
    fmi_version = _check_fmi_version(fmi_version)
    if n < 1 or m < 0 or p < 1:
        raise ValueError(f"need n >= 1, m >= 0, p >= 1; got n={n}, m={m}, p={p}")
    if fmi_version == 3:
        has_u = m > 0
        return PlantLayout(
            fmi_version=3,
            n=n,
            m=m,
            p=p,
            Ts=(1,),
            A=(2,),
            B=(3,) if has_u else (),
            C=(4,),
            D=(5,) if has_u else (),
            x0=(6,),
            u=(7,) if has_u else (),
            y=(8,),
            x=(9,),
            time=(0,),
        )
    blocks: dict[str, tuple[int, ...]] = {}
    offset = 0
    for name, size in (
        ("Ts", 1),
        ("A", n * n),
        ("B", n * m),
        ("C", p * n),
        ("D", p * m),
        ("x0", n),
        ("u", m),
        ("y", p),
        ("x", n),
    ):
        blocks[name] = tuple(range(offset, offset + size))
        offset += size
    return PlantLayout(fmi_version=2, n=n, m=m, p=p, **blocks)


# --------------------------------------------------------------------------------------------
# the builder
# --------------------------------------------------------------------------------------------


def build_plant_fmu(
    out_path: PathLike,
    A: Any,
    B: Any,
    C: Any,
    D: Any,
    x0: Any,
    Ts: float,
    *,
    model_name: str = "plant",
    fmi_version: int = 2,
    description: str = "",
    cache_dir: PathLike | None = None,
) -> pathlib.Path:
    """Build a discrete-time LTI plant as a Co-Simulation FMU.

    Parameters
    ----------
    out_path : path-like
        Where to write the ``.fmu``. If it is an existing directory, ``<model_name>.fmu`` is
        written inside it. Parent directories are created.
    A : array_like, shape (n, n)
        State matrix.
    B : array_like, shape (n, m), or None
        Input matrix; ``None`` or an empty array means no inputs (m = 0).
    C : array_like, shape (p, n)
        Output matrix (p >= 1).
    D : array_like, shape (p, m), or None
        Feedthrough matrix; ``None`` means zeros.
    x0 : array_like, shape (n,) or (n, 1)
        Initial state.
    Ts : float
        Sample period in seconds (> 0).
    model_name : str
        Model identifier and library file name; must be a C identifier of at most 64 chars.
    fmi_version : int
        2 (FMI 2.0 CS) or 3 (FMI 3.0 CS).
    description : str
        ``description`` attribute of the model description.
    cache_dir : path-like, optional
        Content-hash cache directory; defaults to :func:`default_cache_dir`. An identical plant
        (same matrices, sizes, names, FMI version and C sources) is copied from the cache
        instead of being compiled.

    Returns
    -------
    pathlib.Path
        The written FMU.

    Raises
    ------
    ValueError
        Bad shapes or values (the message names the matrix, expected vs got shape).
    FmuBuildError
        No C compiler found (``$CC``, else ``cc``/``gcc``/``clang``) or compilation failed.
    """
    plant, sources, key = _keyed((A, B, C, D, x0, Ts), model_name, fmi_version, description)
    fmi_version = _check_fmi_version(fmi_version)
    token = "{" + "-".join((key[0:8], key[8:12], key[12:16], key[16:20], key[20:32])) + "}"

    out = pathlib.Path(out_path)
    if out.is_dir():
        out = out / f"{model_name}.fmu"
    out.parent.mkdir(parents=True, exist_ok=True)

    cache = pathlib.Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    cached = cache / f"{model_name}-fmi{fmi_version}-{key[:40]}.fmu"
    if cached.is_file() and zipfile.is_zipfile(cached):
        _copy_atomic(cached, out)
        return out

    with tempfile.TemporaryDirectory(prefix="bipform-fmu-") as tmp:
        fmu_tmp = pathlib.Path(tmp) / f"{model_name}.fmu"
        _build(
            fmu_tmp,
            plant,
            model_name,
            fmi_version,
            description,
            token,
            sources,
            pathlib.Path(tmp) / "build",
        )
        try:
            cache.mkdir(parents=True, exist_ok=True)
            _copy_atomic(fmu_tmp, cached)
        except OSError:
            pass  # an unwritable cache only costs a recompilation next time
        _copy_atomic(fmu_tmp, out)
    return out


def build_batch_library(cache_dir: PathLike | None = None) -> pathlib.Path:
    """The batched stepper (``batch.c``) as a shared library in the content-hash cache.

    Compiled on first use, like a plant FMU, into ``cache_dir`` (default
    :func:`default_cache_dir`); the key covers the source, the FMI headers it includes, the
    compile flags and the platform, so a cached library is used without a compiler.

    Returns
    -------
    pathlib.Path
        The library in the cache (it is loaded from there).

    Raises
    ------
    FmuBuildError
        No C compiler, the compilation failed, or the cache is not writable.
    """
    try:
        source = BATCH_SOURCE.read_bytes()
    except OSError as exc:
        raise FmuBuildError(f"C source {BATCH_SOURCE} is missing: {exc}") from exc
    headers = _fmi_headers_dir()
    platform_dir, ext = _platform_binary_dir(2)
    key = hashlib.sha256()
    for part in (
        BUILDER_VERSION.encode(),
        " ".join(_COMPILE_FLAGS).encode(),
        f"{platform_dir}{ext}".encode(),
        source,
        *((headers / name).read_bytes() for name in _BATCH_HEADERS),
    ):
        key.update(part + b"\0")
    cache = pathlib.Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    library = cache / f"bipform_batch-{key.hexdigest()[:40]}{ext}"
    if library.is_file():
        return library
    with tempfile.TemporaryDirectory(prefix="bipform-batch-") as tmp:
        work = pathlib.Path(tmp)
        (work / BATCH_SOURCE.name).write_bytes(source)
        built = work / f"bipform_batch{ext}"
        _compile(work, [BATCH_SOURCE.name], built, what="the batched stepper")
        try:
            cache.mkdir(parents=True, exist_ok=True)
            _copy_atomic(built, library)
        except OSError as exc:
            raise FmuBuildError(
                f"cannot write the batched stepper to the cache {cache}: {exc}"
            ) from exc
    return library


# --------------------------------------------------------------------------------------------
# internals
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Plant:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    x0: np.ndarray
    Ts: float

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    @property
    def p(self) -> int:
        return self.C.shape[0]

    @classmethod
    def from_arrays(cls, A: Any, B: Any, C: Any, D: Any, x0: Any, Ts: Any) -> _Plant:
        A = _float_array("A", A)
        if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] < 1:
            raise ValueError(f"A must be a square (n, n) matrix with n >= 1, got shape {A.shape}")
        n = A.shape[0]

        if B is None:
            B = np.zeros((n, 0))
        else:
            B = _float_array("B", B)
            if B.size == 0 and B.ndim <= 1:
                B = np.zeros((n, 0))
            if B.ndim != 2 or B.shape[0] != n:
                raise ValueError(f"B must have shape (n, m) = ({n}, m), got shape {B.shape}")
        m = B.shape[1]

        C = _float_array("C", C)
        if C.ndim != 2 or C.shape[1] != n or C.shape[0] < 1:
            raise ValueError(
                f"C must have shape (p, n) = (p, {n}) with p >= 1, got shape {C.shape}"
            )
        p = C.shape[0]

        if D is None:
            D = np.zeros((p, m))
        else:
            D = _float_array("D", D)
            if m == 0 and D.size == 0:
                D = np.zeros((p, 0))
            if D.shape != (p, m):
                raise ValueError(f"D must have shape (p, m) = ({p}, {m}), got shape {D.shape}")

        x0 = _float_array("x0", x0)
        if x0.shape not in ((n,), (n, 1)):
            raise ValueError(f"x0 must have shape ({n},) or ({n}, 1), got shape {x0.shape}")
        x0 = x0.reshape(n)

        try:
            Ts_f = float(Ts)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"Ts must be a positive finite number, got {Ts!r}") from exc
        if not (np.isfinite(Ts_f) and Ts_f > 0.0):
            raise ValueError(f"Ts must be a positive finite number, got {Ts!r}")

        # copies: the caller may mutate its arrays afterwards
        return cls(A=A.copy(), B=B.copy(), C=C.copy(), D=D.copy(), x0=x0.copy(), Ts=Ts_f)


def plant_fmu_key(
    A: Any,
    B: Any,
    C: Any,
    D: Any,
    x0: Any,
    Ts: float,
    *,
    model_name: str = "plant",
    fmi_version: int = 2,
    description: str = "",
) -> str:
    """The SHA-256 (hex) of everything :func:`build_plant_fmu` builds an FMU from (matrices,
    sizes, names, FMI version, C sources, builder version): equal keys, identical FMUs."""
    return _keyed((A, B, C, D, x0, Ts), model_name, fmi_version, description)[2]


def _keyed(
    matrices: tuple[Any, ...], model_name: str, fmi_version: int, description: str
) -> tuple[_Plant, dict[str, bytes], str]:
    """Check the options; the plant, the C sources and the cache key of (A, B, C, D, x0, Ts)."""
    fmi_version = _check_fmi_version(fmi_version)
    if not isinstance(model_name, str) or not _MODEL_NAME_RE.fullmatch(model_name):
        raise ValueError(
            f"model_name must be a C identifier of 1-64 characters "
            f"([A-Za-z_][A-Za-z0-9_]*), got {model_name!r}"
        )
    if not isinstance(description, str):
        raise ValueError(f"description must be a str, got {type(description).__name__}")
    plant = _Plant.from_arrays(*matrices)
    sources = _source_files(fmi_version)
    return plant, sources, _cache_key(plant, model_name, fmi_version, description, sources)


def _float_array(name: str, value: Any) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real numeric array: {exc}") from exc
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values (nan or inf)")
    return arr


def _check_fmi_version(fmi_version: Any) -> int:
    mapping = {2: 2, 3: 3, "2": 2, "3": 3, "2.0": 2, "3.0": 3}
    try:
        return mapping[fmi_version]
    except (KeyError, TypeError):
        raise ValueError(f"fmi_version must be 2 or 3, got {fmi_version!r}") from None


def _source_files(fmi_version: int) -> dict[str, bytes]:
    """The C files that go into an FMU of this version (name -> content)."""
    names = (*_HEADERS, *_COMMON_SOURCES, _GLUE[fmi_version])
    files = {}
    for name in names:
        path = C_SOURCE_DIR / name
        try:
            files[name] = path.read_bytes()
        except OSError as exc:
            raise FmuBuildError(f"C source {path} is missing: {exc}") from exc
    return files


def _cache_key(
    plant: _Plant, model_name: str, fmi_version: int, description: str, sources: dict[str, bytes]
) -> str:
    src_hash = hashlib.sha256()
    for name in sorted(sources):
        src_hash.update(name.encode() + b"\0" + sources[name] + b"\0")
    content = {
        "builder": BUILDER_VERSION,
        "fmi": fmi_version,
        "name": model_name,
        "description": description,
        "dims": [plant.n, plant.m, plant.p],
        "A": [float(v).hex() for v in plant.A.ravel()],
        "B": [float(v).hex() for v in plant.B.ravel()],
        "C": [float(v).hex() for v in plant.C.ravel()],
        "D": [float(v).hex() for v in plant.D.ravel()],
        "x0": [float(v).hex() for v in plant.x0.ravel()],
        "Ts": plant.Ts.hex(),
        "sources": src_hash.hexdigest(),
    }
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _copy_atomic(src: pathlib.Path, dst: pathlib.Path) -> None:
    """Copy via a temporary file + rename so readers never see a partial FMU."""
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent)
    os.close(fd)
    try:
        shutil.copyfile(src, tmp_name)
        os.chmod(tmp_name, 0o644)  # mkstemp creates 0600
        os.replace(tmp_name, dst)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except OSError:
            pass
        raise


def _fmi_headers_dir() -> pathlib.Path:
    """The FMI 2/3 headers shipped inside the installed fmpy package (``fmpy/c-code``)."""
    import fmpy  # lazy: only needed when compiling

    path = pathlib.Path(fmpy.__file__).resolve().parent / "c-code"
    if not (path / "fmi2Functions.h").is_file() or not (path / "fmi3Functions.h").is_file():
        raise FmuBuildError(f"FMI headers not found in {path} (is fmpy installed correctly?)")
    return path


def _platform_binary_dir(fmi_version: int) -> tuple[str, str]:
    """(binaries/<dir>, library extension) for this machine, as fmpy expects them."""
    import fmpy  # lazy

    folder = fmpy.platform if fmi_version == 2 else fmpy.platform_tuple
    return folder, fmpy.sharedLibraryExtension


def _find_compiler() -> list[str]:
    cc = os.environ.get("CC", "")
    if cc.strip():
        try:
            argv = shlex.split(cc)
        except ValueError as exc:
            raise FmuBuildError(f"cannot parse $CC={cc!r}: {exc}") from exc
        exe = shutil.which(argv[0])
        if exe is None:
            raise FmuBuildError(f"C compiler {argv[0]!r} from $CC={cc!r} not found")
        return [exe, *argv[1:]]
    for name in ("cc", "gcc", "clang"):
        exe = shutil.which(name)
        if exe is not None:
            return [exe]
    raise FmuBuildError("no C compiler found: set $CC or install cc/gcc")


def _compile(
    sources_dir: pathlib.Path,
    c_files: Sequence[str],
    output: pathlib.Path,
    what: str = "the plant FMU",
) -> None:
    global _compilations
    compiler = _find_compiler()
    # run inside sources/ with relative file names: no temporary paths end up in the binary,
    # so rebuilding an identical plant gives a byte-identical FMU
    cmd = [
        *compiler,
        *_COMPILE_FLAGS,
        "-I.",
        "-I" + str(_fmi_headers_dir()),
        *c_files,
        "-o",
        str(output.resolve()),
        "-lm",
    ]
    with _compile_lock:
        _compilations += 1
    try:
        proc = subprocess.run(
            cmd,
            cwd=sources_dir,
            capture_output=True,
            text=True,
            timeout=_COMPILE_TIMEOUT_S,
            check=False,
        )
    except OSError as exc:
        raise FmuBuildError(f"could not run the C compiler {compiler[0]!r}: {exc}") from exc
    except subprocess.TimeoutExpired as exc:
        raise FmuBuildError(
            f"C compiler timed out after {_COMPILE_TIMEOUT_S:.0f} s: {shlex.join(cmd)}"
        ) from exc
    if proc.returncode != 0 or not output.is_file():
        details = "\n".join(s for s in (proc.stderr.strip(), proc.stdout.strip()) if s)
        raise FmuBuildError(
            f"compiling {what} failed (exit status {proc.returncode}):\n"
            f"  {shlex.join(cmd)}\n" + (details if details else "(the compiler printed nothing)")
        )


def _c_array(values: np.ndarray) -> str:
    flat = [float(v).hex() for v in values.ravel()]
    if not flat:
        flat = ["0.0"]  # zero-size arrays are padded to one element (PLANT_NU_ALLOC)
    return "{" + ", ".join(flat) + "}"


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _config_header(plant: _Plant, model_name: str, token: str) -> str:
    return "\n".join(
        [
            "/* plant_config.h -- generated by bipform.fmus.builder; do not edit. */",
            "#ifndef PLANT_CONFIG_H",
            "#define PLANT_CONFIG_H",
            f"#define PLANT_NX {plant.n}",
            f"#define PLANT_NU {plant.m}",
            f"#define PLANT_NY {plant.p}",
            f"#define PLANT_MODEL_IDENTIFIER {_c_string(model_name)}",
            f"#define PLANT_INSTANTIATION_TOKEN {_c_string(token)}",
            f"#define PLANT_DEFAULT_TS {plant.Ts.hex()}",
            f"#define PLANT_DEFAULT_A {_c_array(plant.A)}",
            f"#define PLANT_DEFAULT_B {_c_array(plant.B)}",
            f"#define PLANT_DEFAULT_C {_c_array(plant.C)}",
            f"#define PLANT_DEFAULT_D {_c_array(plant.D)}",
            f"#define PLANT_DEFAULT_X0 {_c_array(plant.x0)}",
            "#endif",
            "",
        ]
    )


def _num(v: float) -> str:
    """Shortest round-tripping decimal for an XML start value."""
    return repr(float(v))


_LOG_CATEGORIES = """  <LogCategories>
    <Category name="logEvents" description="Initialisation and other informational messages"/>
    <Category name="logStatusError" description="Errors (always reported)"/>
  </LogCategories>"""


def _model_description_fmi2(
    plant: _Plant, model_name: str, description: str, token: str, c_files: Sequence[str]
) -> str:
    n, m, p = plant.n, plant.m, plant.p
    lay = plant_layout(n, m, p, 2)
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "<fmiModelDescription",
        '  fmiVersion="2.0"',
        f"  modelName={quoteattr(model_name)}",
        f"  guid={quoteattr(token)}",
        f"  description={quoteattr(description)}",
        '  generationTool="bipform.fmus.builder"',
        '  variableNamingConvention="structured"',
        '  numberOfEventIndicators="0">',
        f"  <CoSimulation modelIdentifier={quoteattr(model_name)}",
        '    canHandleVariableCommunicationStepSize="true"',
        '    canGetAndSetFMUstate="true"',
        '    canSerializeFMUstate="true"',
        '    providesDirectionalDerivative="false">',
        "    <SourceFiles>",
        *(f"      <File name={quoteattr(f)}/>" for f in c_files),
        "    </SourceFiles>",
        "  </CoSimulation>",
        '  <UnitDefinitions><Unit name="s"><BaseUnit s="1"/></Unit></UnitDefinitions>',
        _LOG_CATEGORIES,
        f'  <DefaultExperiment startTime="0" stepSize="{_num(plant.Ts)}"/>',
        "  <ModelVariables>",
    ]

    def param(name: str, vr: int, value: float, desc: str = "", unit: str = "") -> None:
        d = f" description={quoteattr(desc)}" if desc else ""
        u = f' unit="{unit}"' if unit else ""
        lines.append(
            f'    <ScalarVariable name="{name}" valueReference="{vr}"{d} causality="parameter"'
            f' variability="fixed" initial="exact"><Real start="{_num(value)}"{u}/>'
            "</ScalarVariable>"
        )

    param("Ts", lay.Ts[0], plant.Ts, "sample period", "s")
    for label, mat, vrs in (
        ("A", plant.A, lay.A),
        ("B", plant.B, lay.B),
        ("C", plant.C, lay.C),
        ("D", plant.D, lay.D),
    ):
        rows, cols = mat.shape
        for i in range(rows):
            for j in range(cols):
                param(f"{label}[{i + 1},{j + 1}]", vrs[i * cols + j], mat[i, j])
    for i in range(n):
        param(f"x0[{i + 1}]", lay.x0[i], plant.x0[i], "initial state")
    for l_ in range(m):
        lines.append(
            f'    <ScalarVariable name="u[{l_ + 1}]" valueReference="{lay.u[l_]}"'
            ' description="input" causality="input" variability="discrete">'
            '<Real start="0"/></ScalarVariable>'
        )
    for j in range(p):
        lines.append(
            f'    <ScalarVariable name="y[{j + 1}]" valueReference="{lay.y[j]}"'
            ' description="output C x + D u" causality="output" variability="discrete"'
            ' initial="calculated"><Real/></ScalarVariable>'
        )
    for i in range(n):
        lines.append(
            f'    <ScalarVariable name="x[{i + 1}]" valueReference="{lay.x[i]}"'
            ' description="state x(k)" causality="output" variability="discrete"'
            ' initial="calculated"><Real/></ScalarVariable>'
        )
    lines.append("  </ModelVariables>")

    # FMI 2 dependencies are 1-based indices into ModelVariables; here index = vr + 1
    def idx(vr: int) -> int:
        return vr + 1

    lines += ["  <ModelStructure>", "    <Outputs>"]
    for j in range(p):
        deps = " ".join(str(idx(lay.u[l_])) for l_ in range(m) if plant.D[j, l_] != 0.0)
        lines.append(f'      <Unknown index="{idx(lay.y[j])}" dependencies="{deps}"/>')
    for i in range(n):
        lines.append(f'      <Unknown index="{idx(lay.x[i])}" dependencies=""/>')
    lines += ["    </Outputs>", "    <InitialUnknowns>"]
    for j in range(p):
        # omitted dependencies = depends on all knowns (x0, C, D, u): always correct
        lines.append(f'      <Unknown index="{idx(lay.y[j])}"/>')
    for i in range(n):
        lines.append(f'      <Unknown index="{idx(lay.x[i])}" dependencies="{idx(lay.x0[i])}"/>')
    lines += ["    </InitialUnknowns>", "  </ModelStructure>", "</fmiModelDescription>", ""]
    return "\n".join(lines)


def _model_description_fmi3(plant: _Plant, model_name: str, description: str, token: str) -> str:
    n, m, p = plant.n, plant.m, plant.p
    lay = plant_layout(n, m, p, 3)
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "<fmiModelDescription",
        '  fmiVersion="3.0"',
        f"  modelName={quoteattr(model_name)}",
        f"  instantiationToken={quoteattr(token)}",
        f"  description={quoteattr(description)}",
        '  generationTool="bipform.fmus.builder"',
        '  variableNamingConvention="structured">',
        f"  <CoSimulation modelIdentifier={quoteattr(model_name)}",
        '    canHandleVariableCommunicationStepSize="true"',
        '    canGetAndSetFMUState="true"',
        '    canSerializeFMUState="true"',
        '    hasEventMode="false"/>',
        '  <UnitDefinitions><Unit name="s"><BaseUnit s="1"/></Unit></UnitDefinitions>',
        _LOG_CATEGORIES,
        f'  <DefaultExperiment startTime="0" stepSize="{_num(plant.Ts)}"/>',
        "  <ModelVariables>",
        f'    <Float64 name="time" valueReference="{lay.time[0]}" causality="independent"'
        ' variability="continuous" description="simulation time"/>',
        f'    <Float64 name="Ts" valueReference="{lay.Ts[0]}" causality="parameter"'
        f' variability="fixed" initial="exact" start="{_num(plant.Ts)}" unit="s"'
        ' description="sample period"/>',
    ]

    def array(
        name: str,
        vrs: tuple[int, ...],
        attrs: str,
        shape: tuple[int, ...],
        start: np.ndarray | None,
        desc: str,
    ) -> None:
        if not vrs:
            return
        s = ""
        if start is not None:
            s = ' start="' + " ".join(_num(v) for v in start.ravel()) + '"'
        dims = "".join(f'<Dimension start="{d}"/>' for d in shape)
        lines.append(
            f'    <Float64 name="{name}" valueReference="{vrs[0]}" {attrs}{s}'
            f" description={quoteattr(desc)}>{dims}</Float64>"
        )

    par = 'causality="parameter" variability="fixed" initial="exact"'
    array("A", lay.A, par, (n, n), plant.A, "state matrix (row-major)")
    array("B", lay.B, par, (n, m), plant.B, "input matrix (row-major)")
    array("C", lay.C, par, (p, n), plant.C, "output matrix (row-major)")
    array("D", lay.D, par, (p, m), plant.D, "feedthrough matrix (row-major)")
    array("x0", lay.x0, par, (n,), plant.x0, "initial state")
    array("u", lay.u, 'causality="input" variability="discrete"', (m,), np.zeros(m), "input")
    out = 'causality="output" variability="discrete" initial="calculated"'
    array("y", lay.y, out, (p,), None, "output C x + D u")
    array("x", lay.x, out, (n,), None, "state x(k)")
    lines.append("  </ModelVariables>")

    y_deps = str(lay.u[0]) if (m > 0 and np.any(plant.D != 0.0)) else ""
    lines += [
        "  <ModelStructure>",
        f'    <Output valueReference="{lay.y[0]}" dependencies="{y_deps}"/>',
        f'    <Output valueReference="{lay.x[0]}" dependencies=""/>',
        f'    <InitialUnknown valueReference="{lay.y[0]}"/>',
        f'    <InitialUnknown valueReference="{lay.x[0]}" dependencies="{lay.x0[0]}"/>',
        "  </ModelStructure>",
        "</fmiModelDescription>",
        "",
    ]
    return "\n".join(lines)


def _build_description_fmi3(model_name: str, c_files: Sequence[str]) -> str:
    return "\n".join(
        [
            '<?xml version="1.0" encoding="UTF-8"?>',
            '<fmiBuildDescription fmiVersion="3.0">',
            f"  <BuildConfiguration modelIdentifier={quoteattr(model_name)}>",
            '    <SourceFileSet language="C99">',
            *(f"      <SourceFile name={quoteattr(f)}/>" for f in c_files),
            "    </SourceFileSet>",
            "  </BuildConfiguration>",
            "</fmiBuildDescription>",
            "",
        ]
    )


def _build(
    fmu_path: pathlib.Path,
    plant: _Plant,
    model_name: str,
    fmi_version: int,
    description: str,
    token: str,
    sources: dict[str, bytes],
    work: pathlib.Path,
) -> None:
    sources_dir = work / "sources"
    sources_dir.mkdir(parents=True)
    files = dict(sources)
    files["plant_config.h"] = _config_header(plant, model_name, token).encode()
    for name, content in files.items():
        (sources_dir / name).write_bytes(content)
    c_files = [*_COMMON_SOURCES, _GLUE[fmi_version]]

    platform_dir, ext = _platform_binary_dir(fmi_version)
    library = work / f"{model_name}{ext}"
    _compile(sources_dir, c_files, library)

    if fmi_version == 2:
        md = _model_description_fmi2(plant, model_name, description, token, c_files)
    else:
        md = _model_description_fmi3(plant, model_name, description, token)
        files["buildDescription.xml"] = _build_description_fmi3(model_name, c_files).encode()

    entries: list[tuple[str, bytes, int]] = [
        ("modelDescription.xml", md.encode("utf-8"), 0o644),
        (f"binaries/{platform_dir}/{model_name}{ext}", library.read_bytes(), 0o755),
    ]
    entries += [(f"sources/{name}", files[name], 0o644) for name in sorted(files)]
    with zipfile.ZipFile(fmu_path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data, mode in entries:
            info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (0o100000 | mode) << 16
            zf.writestr(info, data)

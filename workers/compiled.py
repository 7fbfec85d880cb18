"""NLP solvers whose functions are compiled C, built once per machine and kept on disk.

CasADi's own ``jit`` compiles a solver's functions in every process that builds it (213–261 s
for the cartpole's, docs/synthesis.md), so a shard worker would pay it again each time. Here
the solver's functions are generated as C once (``Function.generate_dependencies``), compiled by
the system's C compiler into a shared library named by the hash of the serialized NLP (with the
plugin, compiler, flags and CasADi's version), and every later process of the machine loads the
library (``nlpsol(name, plugin, "lib.so", opts)``) in milliseconds. Two processes that miss the
cache together compile it once: the second waits on the first's file lock. Without a C compiler
the interpreted solver is used; a compilation that failed leaves a ``.failed`` file with the
compiler's message beside where the library would be, so later processes run interpreted at
once instead of paying the C generation again (delete it to try again).
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca

log = logging.getLogger("paampc.compiled")

CACHE_ENV = "PAAMPC_COMPILED_CACHE"
"""Environment variable naming the directory of the compiled libraries (default
``~/.cache/paampc/compiled``)."""
COMPILE_FLAGS = ("-O1", "-fPIC", "-shared")
"""-O1, as the in-process jit measured before (docs/synthesis.md); higher levels were not measured."""


def cache_dir() -> Path:
    """Where the compiled libraries of this machine are kept."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "paampc" / "compiled")


def compiler() -> str | None:
    """The C compiler used (``CC``, else cc or gcc), None if there is none."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and shutil.which(name):
            return name
    return None


def compiled_nlpsol(name: str, plugin: str, nlp: dict[str, ca.SX], options: dict[str, object]) -> ca.Function:
    """``nlpsol(name, plugin, nlp, options)`` with its functions compiled (see the module); the
    interpreted solver where no C compiler is found or the compilation fails (logged)."""
    cc = compiler()
    if cc is None:
        log.warning("no C compiler (cc, gcc or $CC): %s runs interpreted", name)
        return ca.nlpsol(name, plugin, nlp, options)
    # the library holds the NLP's functions only: a cold and a warm solver of one NLP share it,
    # and the serialized NLP is the same in every process that builds it
    problem = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).serialize()
    key = " ".join((problem, plugin, cc, *COMPILE_FLAGS, ca.__version__))
    library = cache_dir() / f"{plugin}-{hashlib.sha256(key.encode()).hexdigest()[:24]}.so"
    try:
        library.parent.mkdir(parents=True, exist_ok=True)
        with open(f"{library}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # one process compiles; the others wait, then load
            failed = _failure_marker(library)
            if not library.exists() and failed.exists():
                log.warning("compiling %s failed before (%s): %s runs interpreted", library, failed, name)
                return ca.nlpsol(name, plugin, nlp, options)
            # the interpreted solver is built only where it is needed: to generate the C, or instead
            if not library.exists() and not _compile(ca.nlpsol(name, plugin, nlp, options).serialize(), cc, library):
                return ca.nlpsol(name, plugin, nlp, options)
    except OSError as exc:  # a cache that cannot be written (a read-only home, a full disk)
        log.warning("no compiled-solver cache at %s (%s): %s runs interpreted", library.parent, exc, name)
        return ca.nlpsol(name, plugin, nlp, options)
    return ca.nlpsol(name, plugin, str(library), options)


def _failure_marker(library: Path) -> Path:
    """The file that says the compilation of ``library`` failed, with the compiler's message."""
    return library.with_suffix(".failed")


def _compile(solver: str, cc: str, library: Path) -> bool:
    """Generate the C of the NLP functions of the serialized ``solver`` and compile it into
    ``library``; False, with the failure marker written, where a step fails."""
    with tempfile.TemporaryDirectory(dir=library.parent) as tmp:
        (Path(tmp) / "solver.casadi").write_text(solver)
        # generate_dependencies writes into the working directory: a process of its own there
        generate = "import casadi; casadi.Function.deserialize(open('solver.casadi').read())"
        generate += ".generate_dependencies('nlp.c', {'with_header': False})"
        log.info("compiling the NLP's functions into %s", library)
        steps = ([sys.executable, "-c", generate], [cc, *COMPILE_FLAGS, "nlp.c", "-o", library.name, "-lm"])
        for step in steps:
            run = subprocess.run(step, cwd=tmp, capture_output=True)
            if run.returncode != 0:
                message = run.stderr.decode()[-500:]
                log.warning("compiling %s failed, it runs interpreted: %s", library, message)
                _failure_marker(library).write_text(f"{' '.join(map(str, step))}\n{message}")
                return False
        os.replace(Path(tmp) / library.name, library)  # whole or absent, never half written
    return True

"""``tmd-bayes reproduce``: the paper's whole pipeline, one report beside the paper's published results.

Stages (each prints one line with its wall time):

1. the two-mass system of Eq. 1 / Fig. 6 with odeint and with RK4 (:mod:`tmd_bayes.physics.twomass`);
2. the building with no TMD, the literature TMD and the paper's optimum (:mod:`tmd_bayes.physics.simulate`), and the
   same with the record fed in g as if it were m/s² (the likely reason the paper's Figs. 7-8 are ten times
   smaller);
3. the ground-truth posterior on a grid (:func:`tmd_bayes.inference.grid.grid_posterior`), drawn over the samplers';
4. random-walk Metropolis-Hastings with Table I at the paper's scale (:func:`tmd_bayes.inference.mh.sample_mh`);
5. the same with the proposal adapted during burn-in (``tmd-bayes sample --adapt``);
6. the same with the appendix listing's options (prior-only acceptance, accepted states only);
7. a PyMC run (:func:`tmd_bayes.inference.pymc_run.sample_pymc`) when that module is installed.

Stages 4-8 are computed in forked background processes from the start while stages 1-3 run, and each
section is drawn as soon as its results are there (``processes=1``: all in order in this process).
This module computes each stage and returns its results; :mod:`tmd_bayes.workflows.paper_page` writes them
onto the page (it reuses :func:`tmd_bayes.report.sections.run_sections` for every run). Everything is written into a
temporary folder that replaces the output folder only when the whole pipeline succeeded.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tmd_bayes.config import ModelConfig
from tmd_bayes.fileio import atomic_dir
from tmd_bayes.inference.params import PARAM_NAMES
from tmd_bayes.physics.records import G
from tmd_bayes.report import compute
from tmd_bayes.report.html import Page, fmt
from tmd_bayes.report.sections import analyse_run, one_line
from tmd_bayes.workflows import paper_page as pp
from tmd_bayes.workflows.paper_page import PAPER_FIG_PEAK, PAPER_PICK

__all__ = ["PAPER_PICK", "PAPER_FIG_PEAK", "ReproduceSettings", "reproduce", "two_mass", "building", "grid_stage",
           "prior_stats", "mh_stage", "pymc_stage", "integrators_stage", "warm_up_kernels"]


@dataclass(frozen=True)
class ReproduceSettings:
    """Scale of the pipeline.

    Attributes
    ----------
    iterations : int
        MH iterations per chain, burn-in included (paper: 1e5).
    chains : int
        MH chains (>= 2 so that R-hat exists).
    burn : float
        Burn-in fraction (paper: 0.1).
    seed : int
        Seed of every run (MH chains get SeedSequence(seed).spawn(chains)).
    pymc_sampler, pymc_draws, pymc_tune, pymc_chains
        The PyMC run (draws / tune None: the model's ``[pymc]`` table, else 1000 each).
    grid_n : int
        Cells per axis of the ground-truth grid posterior (0: skip it).
    two_mass_t_end, two_mass_dt : float
        Time grid of the Fig. 6 system, s.
    quick : bool
        Marks the page as the --quick scale.
    processes : int or None
        1: every stage in the calling process, one after the other (each MH run's chains in sequence).
        Otherwise, where processes can be forked, stages 4-8 run in background processes (:func:`reproduce`),
        each MH run's chains in sequence in its process; where they cannot, MH worker processes per run
        (None: one per chain up to the CPU count).
    integrator_substeps : tuple of int
        Substeps of the work-precision diagram (section 8).
    integrator_min_cpu : float
        CPU seconds each work-precision timing is repeated for (the fastest run counts; 0: one run).
    """

    iterations: int
    chains: int
    burn: float
    seed: int
    pymc_sampler: str = "nuts"
    pymc_draws: int | None = None
    pymc_tune: int | None = None
    pymc_chains: int = 2
    grid_n: int = 32
    two_mass_t_end: float = 60.0
    two_mass_dt: float = 0.01
    quick: bool = False
    processes: int | None = None
    integrator_substeps: tuple = (1, 2, 4, 8, 16)
    integrator_min_cpu: float = 0.1

    #: draws per chain of the paper-scale PyMC run: with 1000 (PyMC's default) c_d's tail ESS came to 288 on one
    #: CPU (505 on another), under the 400 the convergence check asks for; 2000 give about twice that
    PAPER_PYMC_DRAWS = 2000

    @classmethod
    def paper(cls, model: ModelConfig, seed: int | None = None) -> "ReproduceSettings":
        """The paper's scale: the model's [sampler] (Table I: 1e5 iterations, 10 % burn-in), >= 2 chains; the
        PyMC run with :data:`PAPER_PYMC_DRAWS` draws per chain (tune: the model's [pymc] table)."""
        s = model.sampler
        return cls(s.iterations, max(2, s.chains), s.burn, s.seed if seed is None else seed,
                   pymc_draws=cls.PAPER_PYMC_DRAWS)

    @classmethod
    def quick_scale(cls, model: ModelConfig, seed: int | None = None) -> "ReproduceSettings":
        """A scale that finishes in well under a minute (CI, first-time users)."""
        s = model.sampler
        return cls(3000, 2, s.burn, s.seed if seed is None else seed, pymc_sampler="demetropolisz",
                   pymc_draws=300, pymc_tune=300, pymc_chains=2, grid_n=16, two_mass_t_end=30.0, quick=True,
                   integrator_substeps=(1, 2, 4), integrator_min_cpu=0.0)


class _Log:
    """One line per stage, with its wall time, to ``stream``."""

    def __init__(self, stream, n):
        self.stream, self.n, self.k, self.t0 = stream, n, 0, time.perf_counter()

    def start(self, what, k=None):
        self.k = self.k + 1 if k is None else k
        self.t = time.perf_counter()
        print(f"[{self.k}/{self.n}] {what} ...", file=self.stream, flush=True)

    def done(self, msg=""):
        dt = time.perf_counter() - self.t
        print(f"[{self.k}/{self.n}] done in {dt:.1f} s" + (f": {msg}" if msg else ""), file=self.stream, flush=True)
        return dt


# --------------------------------------------------------------------------------------------- stages
def two_mass(s: ReproduceSettings) -> dict:
    """Stage 1: the Fig. 6 system with odeint and RK4 on the same time grid."""
    from tmd_bayes.physics.twomass import solve_odeint, solve_rk4

    t = np.arange(0.0, s.two_mass_t_end + 0.5 * s.two_mass_dt, s.two_mass_dt)
    y_ode, y_rk4 = solve_odeint(t), solve_rk4(t)
    return {"t": t, "y_ode": y_ode, "y_rk4": y_rk4, "max_diff": float(np.max(np.abs(y_ode - y_rk4))),
            "max_diff_x": float(np.max(np.abs(y_ode[:, [0, 2]] - y_rk4[:, [0, 2]])))}


def building(model: ModelConfig) -> dict:
    """Stage 2: no TMD, the literature TMD and the paper's optimum, with the record in m/s^2 and in g read as m/s^2."""
    record = model.record()
    designs = {"literature TMD": "reference"} if "reference" in model.cases else {}
    designs["paper's optimum"] = "paper" if "paper" in model.cases else PAPER_PICK
    rows = compute.response_table(model, designs, record=record)
    as_g = dataclasses.replace(record, acc=record.acc / G, name=record.name + " (g read as m/s^2)")
    rows_g = compute.response_table(model, designs, record=as_g)
    t = rows[0].time
    win = (t >= 9.0) & (t <= 11.0)
    return {"rows": rows, "rows_g": rows_g, "record": record, "time": t,
            "near10": float(np.max(np.abs(rows[0].top_disp[win]))),
            "near10_g": float(np.max(np.abs(rows_g[0].top_disp[win])))}


def prior_stats(model) -> dict[str, tuple[float, float, float]]:
    """(mean, sd, mode) of each marginal prior, paper units."""
    from tmd_bayes.inference.priors import JointPrior

    joint = JointPrior.from_config(model.priors)
    out = {}
    for name in PARAM_NAMES:
        pr = joint.priors[name]
        sp = pr.to_scipy()
        x = np.linspace(*sp.ppf([1e-6, 1 - 1e-6]), 20001)
        mode = float(x[int(np.argmax(pr.logpdf(x)))])
        out[name] = (float(sp.mean()), float(sp.std()), mode)
    return out


def grid_stage(model, s: ReproduceSettings, pri: dict) -> tuple[dict | None, str]:
    """Stage 3: the grid posterior as ground truth, also with the g values read as m/s^2; (results, note)
    with results None and the reason in ``note`` when there is no grid."""
    try:
        from tmd_bayes.inference.grid import grid_posterior
    except ModuleNotFoundError as e:
        if e.name != "tmd_bayes.inference.grid":
            raise
        return None, "Grid posterior: not available in this build."
    if s.grid_n < 2:
        return None, "Grid posterior: skipped (grid_n < 2)."
    from tmd_bayes.inference.likelihood import Likelihood

    g = grid_posterior(model, n=s.grid_n)
    rec = model.record()
    rec_g = dataclasses.replace(rec, acc=rec.acc / G, name=rec.name + " (g read as m/s^2)")
    lk_g = Likelihood(model.building, rec_g, model.sigma, model.tmd_floor, model.substeps)
    gg = grid_posterior(model, n=s.grid_n, likelihood=lk_g)
    marg = {n: (np.asarray(g.centers[i]), np.asarray(g.marginal(i))) for i, n in enumerate(PARAM_NAMES)}
    moved = [abs(g.means[i] - pri[n][0]) / pri[n][1] for i, n in enumerate(PARAM_NAMES)]
    moved_g = [abs(gg.means[i] - pri[n][0]) / pri[n][1] for i, n in enumerate(PARAM_NAMES)]
    return {"grid": g, "grid_g": gg, "marginals": marg, "means": np.asarray(g.means), "sds": np.asarray(g.sds),
            "means_g": np.asarray(gg.means), "moved": moved, "moved_g": moved_g}, ""


def mh_stage(model, s: ReproduceSettings, progress: bool, **options):
    """Stages 4-6: one MH run at the pipeline's scale and its analysis: (idata, RunAnalysis)."""
    from tmd_bayes.inference.mh import sample_mh

    # every chain from Table I's initial guess, as the paper does (tmd-bayes sample defaults to --init dispersed)
    kw = dict(chains=s.chains, iterations=s.iterations, burn=s.burn, seed=s.seed, progress=progress, init="paper",
              **options)
    if s.processes is not None:
        kw["processes"] = s.processes
    idata = sample_mh(model, **kw)
    return idata, analyse_run(idata, model=model, compare={"paper": PAPER_PICK})


def pymc_stage(model, s: ReproduceSettings, progress: bool):
    """Stage 7: the PyMC run and its analysis, or None when PyMC is not installed."""
    try:
        pymc_run = importlib.import_module("tmd_bayes.inference.pymc_run")
    except ModuleNotFoundError as e:
        if e.name not in ("tmd_bayes.inference.pymc_run", "pymc", "pytensor"):
            raise
        return None
    idata = pymc_run.sample_pymc(model, sampler=s.pymc_sampler, chains=s.pymc_chains, draws=s.pymc_draws,
                                 tune=s.pymc_tune, seed=s.seed, cores=min(2, s.pymc_chains), progress=progress)
    return idata, analyse_run(idata, model=model, compare={"paper": PAPER_PICK})


def integrators_stage(model, s: ReproduceSettings):
    """Stage 8: work-precision of RK4, Newmark, central difference and generalized-α (and OpenSeesPy's Newmark
    when installed) on the model's building with the literature TMD (if the model has it) under its record."""
    from tmd_bayes.workflows.work_precision import work_precision

    name = "reference" if "reference" in model.cases else "none"
    tmd = model.tmd(name) if name != "none" else None
    return work_precision(model.building, tmd, model.record(), substeps=s.integrator_substeps,
                          rho_inf=model.rho_inf, tmd_name="literature TMD" if tmd is not None else "none",
                          min_cpu=s.integrator_min_cpu)


# --------------------------------------------------------------------------------------------- background
def _to_file(path: Path) -> None:
    """Send this process's standard output and error (file descriptors 1 and 2, so also what its child processes
    and C code write, e.g. PyMC's chain processes) to ``path``."""
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except (AttributeError, ValueError, OSError):
            pass
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
    finally:
        os.close(fd)


def _lane(jobs, folder: Path, conn) -> None:
    """A background process: run ``jobs`` [(key, fn)] in order, pickle each result to ``folder/key.pkl`` and
    send ``(key, "ok", (wall s, CPU s))`` (CPU of this process and its finished children), or
    ``(key, "error", (exception or None, traceback text))`` and stop.

    What a job prints (its console output, e.g. PyMC's log lines) goes to ``folder/key.log``, not to the
    terminal, where it would land under whatever stage the main process is showing; the main process prints it
    with the job's own stage (:meth:`_Background.output`)."""
    import pickle
    import traceback

    for i, (key, fn) in enumerate(jobs):
        _to_file(folder / f"{key}.log")
        if i == 0:  # Python's own streams onto descriptors 1 and 2 too (they may be other objects, e.g. under pytest)
            sys.stdout = open(1, "w", encoding="utf-8", errors="replace", buffering=1, closefd=False)
            sys.stderr = open(2, "w", encoding="utf-8", errors="replace", buffering=1, closefd=False)
        w0, t0 = time.perf_counter(), os.times()
        try:
            out = fn()
            _to_file(folder / f"{key}.log")  # flushes what the job left in Python's buffers
            with open(folder / f"{key}.pkl", "wb") as fh:
                pickle.dump(out, fh, protocol=pickle.HIGHEST_PROTOCOL)
        except BaseException as e:  # noqa: BLE001 - handed to the main process, which raises it
            tb = traceback.format_exc()
            try:
                pickle.dumps(e)
            except Exception:  # noqa: BLE001
                e = None
            conn.send((key, "error", (e, tb)))
            conn.close()
            return
        t1 = os.times()
        cpu = sum(t1[i] - t0[i] for i in range(4))
        conn.send((key, "ok", (time.perf_counter() - w0, cpu)))
    conn.close()


def _print_output(text: str, label: str, stream) -> None:
    """A background job's console output, under its own stage: each line prefixed with ``  [label] ``
    (progress-bar redraws, separated by carriage returns, reduced to their last state)."""
    for line in text.split("\n"):
        line = line.rstrip("\r").rsplit("\r", 1)[-1].rstrip()
        if line:
            print(f"  [{label}] {line}", file=stream, flush=True)


class _Background:
    """Stages computed in forked background processes ("lanes", each running its jobs in order) while the main
    process goes on; :meth:`result` waits for one job and returns ``(result, (wall s, CPU s))``.

    The results are the same as computed in the main process (every run is seeded; an MH run's chains do not
    depend on the number of processes). Results come back through pickle files in a private temporary folder,
    so a lane never waits for the main process. A lane's error is raised again by :meth:`result`.
    """

    def __init__(self, lanes):
        import shutil
        import tempfile

        from tmd_bayes.physics.fast import THREADS_ENV
        from tmd_bayes.procs import parent_bound_context

        self._rm = shutil.rmtree
        self.dir = Path(tempfile.mkdtemp(prefix="tmd-bayes-reproduce-"))
        # each lane's likelihood uses one thread: the lanes share the cores
        ctx = parent_bound_context("fork", env={THREADS_ENV: "1"})
        self.procs, self.conns, self.where, self.msgs = [], [], {}, {}
        try:
            for i, jobs in enumerate(lanes):
                r, w = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_lane, args=(jobs, self.dir, w), name=f"tmd-bayes reproduce lane {i}")
                proc.start()
                w.close()
                self.procs.append(proc)
                self.conns.append(r)
                for key, _ in jobs:
                    self.where[key] = i
        except BaseException:
            self.close()
            raise

    def _take(self, i: int) -> None:
        try:
            k, status, info = self.conns[i].recv()
        except EOFError:
            self.procs[i].join(5)
            keys = [k for k, j in self.where.items() if j == i and k not in self.msgs]
            raise RuntimeError(f"reproduce: the background process computing {', '.join(map(repr, keys))} ended "
                               f"without a result (exit code {self.procs[i].exitcode})") from None
        self.msgs[k] = (status, info)

    def arrived(self, key: str) -> bool:
        """Whether ``key``'s result (or error) is here, without waiting."""
        return key in self.msgs

    def wait_any(self, keys) -> None:
        """Wait until one more of ``keys`` (not yet arrived) arrives."""
        from multiprocessing.connection import wait

        lanes = {self.where[k] for k in keys if k not in self.msgs}
        if not lanes:
            return
        ready = wait([self.conns[i] for i in lanes])
        for i in lanes:
            if self.conns[i] in ready:
                self._take(i)
                return

    def result(self, key: str):
        import pickle

        i = self.where[key]
        while key not in self.msgs:
            self._take(i)
        status, info = self.msgs.pop(key)
        if status == "error":
            exc, tb = info
            if exc is not None:
                raise exc from RuntimeError(f"in the background process computing {key!r}:\n{tb}")
            raise RuntimeError(f"reproduce: {key!r} failed in a background process:\n{tb}")
        path = self.dir / f"{key}.pkl"
        with open(path, "rb") as fh:
            out = pickle.load(fh)
        path.unlink()
        return out, info

    def output(self, key: str) -> str:
        """What ``key``'s job printed (standard output and error of its lane while it ran), once: the log is
        removed. Empty when it printed nothing (or its lane has not started it)."""
        path = self.dir / f"{key}.log"
        try:
            text = path.read_text(encoding="utf-8", errors="replace")
        except FileNotFoundError:
            return ""
        path.unlink()
        return text

    def close(self) -> None:
        for proc in self.procs:
            if proc.is_alive():
                proc.terminate()
        for proc in self.procs:
            proc.join(10)
        for c in self.conns:
            c.close()
        self._rm(self.dir, ignore_errors=True)


def background_possible(s: ReproduceSettings) -> bool:
    """Whether :func:`reproduce` computes stages 4-8 in background processes: where processes can be forked,
    unless ``processes == 1`` asks for everything in this process."""
    import multiprocessing as mp

    return s.processes != 1 and "fork" in mp.get_all_start_methods()


def _fill_cache() -> None:
    """The helper process of :func:`warm_up_kernels`: the fallbacks' kernels into numba's cache, and ArviZ's
    histogram (cached by ArviZ; compiled on a fresh environment's first run, where this process draws)."""
    from tmd_bayes.physics.fast import warm_up_fallbacks

    warm_up_fallbacks(with_fast_path=False)
    try:
        from arviz.stats.density_utils import histogram
    except ImportError:  # pragma: no cover - another ArviZ layout
        return
    histogram(np.zeros(4), 2, (0.0, 1.0))  # the two signatures the page's plots use
    histogram(np.zeros(4), np.linspace(0.0, 1.0, 3))


def warm_up_kernels(helper: bool = True) -> None:
    """Compile (first run) or load, in this process, every numba kernel the background processes run, so
    that they inherit them (fork) instead of each compiling its own: the fast path
    (:func:`tmd_bayes.physics.fast.warm_up`), the fast path's fallbacks
    (:func:`tmd_bayes.physics.fast.warm_up_fallbacks`, which PyMC's chain processes otherwise compiled while
    sampling) and ArviZ's variance kernel (not cached by ArviZ: else compiled in every lane). The PyMC lane
    compiles its gradient itself before it starts its chains (:func:`tmd_bayes.inference.pymc_run.sample_pymc`):
    there it runs beside the MH lanes, here it would delay them all (on a loaded machine the first run took
    longer with it here).

    ``helper``: a forked helper process compiles the fallbacks into numba's cache meanwhile (kernels the fast
    path does not run, but for the few the two share with the same signature, of which both write the same
    cache entry), so that on a first run they cost the second
    core rather than the time before the forks; this process then loads them from the cache (where there is
    no cache it compiles them itself)."""
    from tmd_bayes.physics import fast

    proc = None
    if helper and "fork" in __import__("multiprocessing").get_all_start_methods():
        from tmd_bayes.procs import parent_bound_context

        proc = parent_bound_context("fork").Process(target=_fill_cache, name="tmd-bayes reproduce warm-up",
                                                    daemon=True)
        proc.start()
    try:
        fast.warm_up()
    finally:
        if proc is not None:
            proc.join(300)
            if proc.is_alive():
                proc.terminate()
                proc.join()
    fast.warm_up_fallbacks()
    try:
        from arviz.stats.stats_utils import stats_variance_1d
    except ImportError:  # pragma: no cover - another ArviZ layout: its lanes compile it themselves
        return
    stats_variance_1d(np.zeros(4), 1)


# --------------------------------------------------------------------------------------------- pipeline
def reproduce(model: ModelConfig, settings: ReproduceSettings, out_dir: str | Path, *, progress=True,
              dpi: int = 90, stream=None, runs_dir: str | Path | None = None) -> Path:
    """Run the paper's pipeline and write ``out_dir/index.html`` with its figures and CSVs.

    Parameters
    ----------
    model : ModelConfig
    settings : ReproduceSettings
        :meth:`ReproduceSettings.paper` or :meth:`ReproduceSettings.quick_scale`.
    out_dir : path
        Replaced as a whole at the end; left untouched if anything fails.
    progress : bool
        tqdm bars from the samplers (stage lines are always printed).
    stream : file, optional
        Where the stage lines go (default: stderr).
    runs_dir : path, optional
        Also save each run as ``runs_dir/{mh,adapt,listing,pymc}.nc`` (``tmd-bayes report`` reads them).

    Returns
    -------
    Path of ``index.html``.
    """
    stream = stream or sys.stderr
    log = _Log(stream, 8)
    s = settings
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    page = Page("tmd-bayes reproduce: the paper's pipeline" + (" (--quick scale)" if s.quick else ""))
    timings = {}
    runs = {}
    iters = f"{s.chains} chains x {s.iterations:,} iterations, {100 * s.burn:g} % burn-in, seed {s.seed}"
    stages = (("mh", f"MH, Table I ({iters})", "MH (Table I)", {}),
              ("adapt", f"MH with an adapted proposal ({iters}, covariance adapted during burn-in)",
               "MH (adapted)", {"adapt": True}),
              ("listing", f"MH with the listing's options ({iters}, prior-only acceptance, accepted states only)",
               "MH (listing's options)", {"prior_only_acceptance": True, "keep_accepted_only": True}))
    bg = None
    if background_possible(s):
        # stages 4-8 are computed in three background processes from the start (the two-core budget: the MH
        # runs and the work-precision timings in two lanes, PyMC with its chain processes in a third), while
        # this process computes stages 1-3 and then analyses and draws each run as it arrives
        compute._az()  # imported once here, before the forks, rather than in every lane
        warm_up_kernels()  # compiled (first run) or loaded once here: the lanes inherit them
        one = dataclasses.replace(s, processes=1)
        opts = {key: options for key, _, _, options in stages}
        bg = _Background([
            [("mh", lambda: mh_stage(model, one, False, **opts["mh"])),
             ("listing", lambda: mh_stage(model, one, False, **opts["listing"]))],
            [("adapt", lambda: mh_stage(model, one, False, **opts["adapt"])),
             ("integrators", lambda: integrators_stage(model, s))],
            [("pymc", lambda: pymc_stage(model, s, False))]])  # no progress bar in a log
        print(f"stages 4-8 computed in {len(bg.procs)} background processes while stages 1-3 run here",
              file=stream, flush=True)

    background = {}  # stage label -> (wall s, CPU s) of its computation in a background process

    def computed(key, label, fn):
        """(result, note): from the background process, else computed here."""
        if bg is None:
            return fn(), ""
        out, (wall, cpu) = bg.result(key)
        background[label] = (wall, cpu)
        _print_output(bg.output(key), label, stream)
        return out, f" (computed in a background process: {wall:.1f} s wall, {cpu:.1f} s CPU)"

    pri = prior_stats(model)
    try:
        with atomic_dir(out_dir) as tmp:
            log.start("two-mass system (Eq. 1, Fig. 6): odeint vs RK4")
            tm = two_mass(s)
            pp.two_mass_section(page, tmp, tm, s, dpi)
            timings["two-mass system"] = log.done(f"max |odeint - RK4| = {tm['max_diff']:.2e}")

            log.start("building: no TMD / literature TMD / paper's optimum")
            bd = building(model)
            pp.building_section(page, tmp, model, bd, dpi)
            timings["building"] = log.done(f"peak without TMD {bd['rows'][0].peak:.4f} m")

            log.start(f"ground-truth grid posterior ({s.grid_n}^3 cells)")
            gr, note = grid_stage(model, s, pri)
            pp.grid_section(page, s, gr, note, pri)
            timings["grid posterior"] = log.done("means " + ", ".join(f"{n} = {fmt(v)}" for n, v in
                                                                       zip(PARAM_NAMES, gr["means"]))
                                                 if gr else "not available")

            # stages 4-8: each drawn in its own part of the page (joined in order at the end), as soon as the results
            # it needs are there (in the background case in the order they arrive; else computed here in order)
            py_label = f"PyMC ({s.pymc_sampler})"
            wp_what = "integrators compared: work-precision of RK4, Newmark, central difference, generalized-alpha"
            py_what = (f"PyMC ({s.pymc_sampler}, {s.pymc_chains} chains"
                       + (f" x {s.pymc_draws} draws)" if s.pymc_draws else ", draws from the model)"))
            todo = [(key, what, label, (key, "mh"), 4 + i) for i, (key, what, label, _) in enumerate(stages)]
            todo += [("pymc", py_what, py_label, ("pymc", "adapt"), 7),
                     ("integrators", wp_what, "integrators", ("integrators",), 8)]
            funcs = {key: (lambda o=o: mh_stage(model, s, progress, **o)) for key, _, _, o in stages}
            funcs["pymc"] = lambda: pymc_stage(model, s, progress)
            funcs["integrators"] = lambda: integrators_stage(model, s)
            got, parts, hows = {}, {}, {}
            labels = {t[0]: t[2] for t in todo}
            while todo:
                item = next((t for t in todo if bg is None or all(bg.arrived(k) or k in got for k in t[3])), None)
                if item is None:
                    bg.wait_any([k for t in todo for k in t[3] if k not in got])
                    continue
                todo.remove(item)
                key, what, label, needs, number = item
                log.start(what, number)
                for k in needs:
                    if k not in got:
                        got[k], hows[k] = computed(k, labels[k], funcs[k])
                how = hows[key]
                part = parts[key] = Page(page.title, anchor_prefix=f"{key}-")
                if key == "pymc":
                    py = got["pymc"]
                    pp.pymc_section(part, tmp, s, py, got["adapt"][1], gr, dpi)
                    timings[label if py is not None else "PyMC"] = log.done(
                        f"mode bin {one_line(py[1].points)}{how}" if py is not None else "not available")
                elif key == "integrators":
                    wp = got["integrators"]
                    pp.integrators_section(part, tmp, wp, dpi)
                    timings[label] = log.done(f"RK4 at the record step: peak error {wp.paper_row.peak_rel_err:.1e}"
                                              f"{how}")
                else:
                    idata, rep = got[key]
                    pp.mh_section(part, tmp, key, model, s, iters, idata, rep, gr, pri, dpi,
                                  rep_mh=got["mh"][1] if key != "mh" else None)
                    timings[label] = log.done(f"mode bin {one_line(rep.points)}{how}")
            for key in ("mh", "adapt", "listing", "pymc", "integrators"):
                page.extend(parts[key])
                if key in got and key != "integrators" and got[key] is not None:
                    runs[key] = got[key]
            order = ["two-mass system", "building", "grid posterior", "MH (Table I)", "MH (adapted)",
                     "MH (listing's options)", py_label, "PyMC", "integrators"]
            timings = {k: timings[k] for k in order if k in timings}

            total = time.perf_counter() - t_start
            pp.overview(page, model, s, tm, bd, runs, timings, total, gr, background=background)
            (tmp / "index.html").write_text(page.render(), encoding="utf-8")
            pp.write_overview_csv(tmp / "results.csv", bd, runs, gr)
            if runs_dir is not None:
                from tmd_bayes.inference.runfile import save_run

                rd = Path(runs_dir)
                rd.mkdir(parents=True, exist_ok=True)
                for name, (idata, _) in runs.items():
                    save_run(idata, rd / f"{name}.nc")
    finally:
        if bg is not None:
            bg.close()
    print(f"wrote {out_dir / 'index.html'} in {time.perf_counter() - t_start:.1f} s", file=stream, flush=True)
    return out_dir / "index.html"

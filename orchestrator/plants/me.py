"""Model Exchange FMUs as lock-step plants: fmpy's CVode integrates them over each Ts.

A Model Exchange FMU has no doStep: the importer integrates its continuous states. Here
every step k, from k Ts to (k+1) Ts, the input u(k) set by ``set_inputs`` is held (zero-order
hold, as for a Co-Simulation plant) and fmpy's CVode solver (``fmpy.sundials.CVodeSolver``,
SUNDIALS CVODE, BDF with a dense linear solver) integrates the FMU's derivatives with relative
tolerance :data:`ME_RTOL` (absolute tolerance: rtol times each state's nominal value), the
maximum internal step Ts. The solver is re-initialised at every communication point: the
input jumps there. State events (event indicators), time events and completed-integrator-step
events end the integration at the event, run the FMU's event iteration and continue to
(k+1) Ts. What solver and tolerance were used is :attr:`MePlant.integrator` (the run logs it
with the FMU).

Inputs are set, and outputs and states read, through the same FMI getters and setters as
:class:`~bipform.orchestrator.plants.fmu.FmuPlant` (of which this is a subclass): non-finite
values are refused alike; only ``setup`` and ``do_step`` differ.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from typing import Any

import numpy as np

from ...errors import ParticipantError
from .fmu import FmuPlant

__all__ = ["MePlant", "ME_RTOL", "ME_SOLVER", "ME_ORDER_RTOL"]

#: relative tolerance of the CVode integration of Model Exchange followers
ME_RTOL = 1e-10
#: Hankel singular values below this (relative) are integration noise when the order of a
#: Model Exchange follower is chosen automatically (measured: the noise floor of a CVode
#: integration at ME_RTOL is ~1.5e-4 of sigma_1 for 1e-3 pulses; give fmu.order to override)
ME_ORDER_RTOL = 1e-3
#: the integrator, as the log states it
ME_SOLVER = "fmpy.sundials.CVodeSolver (SUNDIALS CVODE, BDF, dense linear solver)"


class _HeldInput:
    """fmpy's solver calls ``input.apply(t)`` at root checks; the inputs are held (ZOH)."""

    def apply(
        self, time: float, continuous: bool = True, discrete: bool = True, after_event: bool = False
    ) -> None:  # noqa: E501
        return None


class MePlant(FmuPlant):
    """A Model Exchange FMU (FMI 2.0 or 3.0) as a lock-step plant (see the module docstring).

    Same parameters as :class:`~bipform.orchestrator.plants.fmu.FmuPlant`, plus ``rtol``.
    """

    INTERFACE = "model_exchange"

    def __init__(self, *args: Any, rtol: float = ME_RTOL, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.rtol = float(rtol)
        self._solver: Any = None
        self._next_event: float | None = None

    @property
    def integrator(self) -> dict[str, Any]:
        """The solver settings (recorded in the identification report and the run log)."""
        return {
            "interface": "Model Exchange",
            "solver": ME_SOLVER,
            "relative_tolerance": self.rtol,
            "max_step": self.Ts,
            "reset_at": "every communication point (the input is held over each Ts)",
        }

    def setup(self) -> None:
        import fmpy
        from fmpy.fmi2 import FMU2Model
        from fmpy.fmi3 import FMU3Model

        me = self.md.modelExchange
        self._tmp = tempfile.mkdtemp(prefix=f"bipform-{self.name}-")
        unzip = fmpy.extract(str(self.path), unzipdir=self._tmp)
        cls = FMU3Model if self.fmi3 else FMU2Model
        try:
            self._slave = cls(
                guid=self.md.guid,
                unzipDirectory=unzip,
                modelIdentifier=me.modelIdentifier,
                instanceName=self.name,
            )
        except Exception as exc:
            shutil.rmtree(self._tmp, ignore_errors=True)
            raise ParticipantError(
                f"{self.name}: cannot load the binary of {self.path.name} for this platform: {exc}",
                participant=self.name,
            ) from None
        if (self.md.generationTool or "").lower().startswith("pythonfmu"):
            from .thirdparty import pythonfmu_exit_guard

            pythonfmu_exit_guard()
        s: Any = self._slave
        try:
            if self.fmi3:
                s.instantiate(loggingOn=True, logMessage=self._logger3)
                s.enterInitializationMode(startTime=0.0)
            else:
                from .fmu import _FMI2_LOGS, _fmi2_callbacks

                _FMI2_LOGS[self.name] = self._log
                s.instantiate(callbacks=_fmi2_callbacks(), loggingOn=True)
                s.setupExperiment(startTime=0.0)
                s.enterInitializationMode()
            self._alive = True
            for nm, val in self._start_values.items():
                v = self._by_name.get(nm)
                if v is None:
                    raise ParticipantError(f"{self.name}: no parameter {nm!r} in {self.path.name}")
                vals = list(np.atleast_1d(np.asarray(val, dtype=float)))
                if self.fmi3:
                    s.setFloat64([v.valueReference], vals)
                else:
                    s.setReal([v.valueReference], vals)
            s.exitInitializationMode()
            self._event_iteration()
            s.enterContinuousTimeMode()
        except ParticipantError:
            raise
        except Exception as exc:  # fmpy raises FMICallException (a bare Exception subclass)
            raise ParticipantError(
                f"{self.name}: initialisation failed: {exc}{self._log_tail()}",
                participant=self.name,
            ) from None
        self._prepare_raw()
        from fmpy.sundials import CVodeSolver

        nx = int(self.md.numberOfContinuousStates)
        self._solver = CVodeSolver(
            nx=nx,
            nz=int(self.md.numberOfEventIndicators),
            get_x=s.getContinuousStates,
            set_x=s.setContinuousStates,
            get_dx=s.getContinuousStateDerivatives if self.fmi3 else s.getDerivatives,
            get_z=s.getEventIndicators,
            get_nominals=s.getNominalsOfContinuousStates,
            set_time=s.setTime,
            input=_HeldInput(),
            startTime=0.0,
            maxStep=self.Ts,
            relativeTolerance=self.rtol,
            maxNumSteps=100_000,
        )

    def _event_iteration(self) -> None:
        """Update the discrete states until they settle (FMI 2 newDiscreteStates, FMI 3 update)."""
        s: Any = self._slave
        update = s.updateDiscreteStates if self.fmi3 else s.newDiscreteStates
        for _ in range(1000):
            needed, terminate, _, _, defined, t_next = update()
            if terminate:
                raise ParticipantError(
                    f"{self.name}: {self.path.name} requested termination in an event "
                    f"iteration{self._log_tail()}",
                    participant=self.name,
                )
            self._next_event = float(t_next) if defined else None
            if not needed:
                return
        raise ParticipantError(
            f"{self.name}: {self.path.name}: the event iteration did not settle in 1000 updates",
            participant=self.name,
        )

    def do_step(self, k: int) -> None:
        """Integrate from k Ts to (k+1) Ts with u(k) held (events handled on the way)."""
        s: Any = self._slave
        t, t_end = k * self.Ts, (k + 1) * self.Ts
        try:
            solver = self._solver
            solver.reset(t)  # u jumped at t: restart the multistep method there
            for _ in range(10_000):
                target = t_end
                if self._next_event is not None and t < self._next_event < t_end:
                    target = self._next_event
                state_event, _, t = solver.step(t, target)
                s.setTime(t)
                step_event = False
                if self.md.modelExchange.needsCompletedIntegratorStep:
                    step_event, terminate = s.completedIntegratorStep()
                    if terminate:
                        raise ParticipantError(
                            f"{self.name}: {self.path.name} requested termination at "
                            f"t = {t:g} s{self._log_tail()}",
                            participant=self.name,
                            step=k,
                        )
                time_event = self._next_event is not None and math.isclose(t, self._next_event)
                if state_event or step_event or time_event:
                    s.enterEventMode()
                    self._event_iteration()
                    s.enterContinuousTimeMode()
                    solver.reset(t)
                if t >= t_end or math.isclose(t, t_end, rel_tol=1e-12, abs_tol=1e-15):
                    break
            else:
                raise ParticipantError(
                    f"{self.name}: {self.path.name}: more than 10000 events in step {k}",
                    participant=self.name,
                    step=k,
                )
        except ParticipantError:
            raise
        except Exception as exc:  # the solver raises RuntimeError/Exception on failure
            raise ParticipantError(
                f"{self.name}: integrating {self.path.name} over step {k} "
                f"(t = {k * self.Ts:g} .. {t_end:g} s) with CVode (rtol {self.rtol:g}) failed: "
                f"{type(exc).__name__}: {exc}{self._log_tail()}",
                participant=self.name,
                step=k,
            ) from None
        self._k = k + 1

    @property
    def can_save_state(self) -> bool:
        me = self.md.modelExchange
        return bool(me is not None and me.canGetAndSetFMUstate)

    def restore_state(self, state: Any, k: int) -> None:
        super().restore_state(state, k)
        if self._solver is not None:
            self._solver.reset(k * self.Ts)

    def terminate(self) -> None:
        self._solver = None
        super().terminate()

"""The simulator side of ``cosim run``, one module per job along the step.

- :mod:`~cosim.run.config`: the run's options; :mod:`~cosim.run.setup`: start poses, insertion, SUMO argv.
- :mod:`~cosim.run.clock`: the lockstep loop (sumo → bus, bus → plant, plant → sumo).
- :mod:`~cosim.run.plant`: the AV plant under a scenario's ``[plant]`` mismatch (docs/mismatch.md).
- :mod:`~cosim.run.observe`: observations; :mod:`~cosim.run.commands`: command sources (live bus,
  recorded, SUMO's driver); :mod:`~cosim.run.world`: the world read once per step.
- :mod:`~cosim.run.goals`: goals and segment hand-over; :mod:`~cosim.run.metrics` and
  :mod:`~cosim.run.summary`: collisions, clearances, traffic metrics and ``summary.json``.
- :mod:`~cosim.run.procs` and :mod:`~cosim.run.signals`: controller processes and stop requests.
- :mod:`~cosim.run.session`: one run end to end.
"""

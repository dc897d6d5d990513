"""The bottom layer both sides share: the bicycle model, frames, bus messages and errors.

It imports nothing from the simulator side (``cosim.run``), ``networks`` or ``controllers``.
"""

"""What a run shows and hands on, from its run folder alone: the picture, the animation, the exports.

``folder`` reads a run folder, ``plot`` draws it (also ``trajectories.png`` at the end of a run),
``render`` animates it, ``export`` writes Parquet, SUMO FCD and INTERACTION-style tracks (docs/viz.md).
"""

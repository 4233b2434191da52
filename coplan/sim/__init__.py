"""Simulator: SUMO intersection networks, their HD maps, and (later) V2X scenes.

``coplan.sim.networks`` builds parametrised intersections with SUMO's netconvert;
``coplan.sim.netmap`` converts any SUMO network into the V2X-Seq HD-map model.
"""

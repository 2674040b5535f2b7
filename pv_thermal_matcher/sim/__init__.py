"""Survey simulator (PV station scene, thermal rendering, flight plan, sensors) and evaluator.

One stage per module:

* :mod:`.scene`: the station's 3D geometry (rows of tilted tables, buildings, trees, terrain) and
  exact ray casting (``Scene.intersect``);
* :mod:`.thermal`: apparent surface temperatures of a sunny day (``ThermalModel.shade``);
* :mod:`.render`: per-pixel ray casting + H20T-like camera realism and palettes (``Renderer``);
* :mod:`.flight`: serpentine strips, strip-end turns and the continuous true trajectory;
* :mod:`.sensors`: GNSS (NavSatFix) and attitude streams on their own clocks, priors at a stamp;
* :mod:`.survey`: the in-memory API (``simulate(SurveyConfig(...)) -> Survey``, ``frames()``);
* :mod:`.truth`: ``GroundTruth`` (``raycast``, ``surface_id``, ``project``, ``visible``) and its
  on-disk format beside the bag (``truth/cameras.csv``, ``priors.csv``, ``scene.json``);
* :mod:`.evaluate`: scores a run's cameras.csv / tie_points.csv against the truth.

Bags are written and read by :mod:`pv_thermal_matcher.io.bags`.
"""

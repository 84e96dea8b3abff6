"""The live view of the fleet.

The Foxglove sink (:mod:`fleetd.view.foxglove`: ``--foxglove``, ``.mcap`` records), the scene it
draws (:mod:`fleetd.view.scene`) and the self-contained page of ``fleetd view``
(:mod:`fleetd.view.page`).
"""

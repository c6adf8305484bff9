"""De-duplication across frames — where the names live now (kept for imports written
before the split):

- :mod:`runtime.paper_rule` — the paper's Eq. 18 rule (:class:`PaperDedup`);
- :mod:`runtime.tracker` — our belt tracker (:class:`BeltTracker`);
- :mod:`runtime.tracker_config` — its settings (:class:`TrackerConfig`,
  :func:`tracker_config_from_calibration`);
- :mod:`runtime.tracks` — its track table and the retired lumps (:class:`Retired`);
- :mod:`runtime.native` — the C binding of its per-frame kernel.
"""
from runtime.paper_rule import PaperDedup
from runtime.tracker import BeltTracker
from runtime.tracker_config import TrackerConfig, tracker_config_from_calibration
from runtime.tracks import Retired, RetiredBatch

__all__ = ["BeltTracker", "PaperDedup", "Retired", "RetiredBatch", "TrackerConfig",
           "tracker_config_from_calibration"]

"""GraspWorld datasets: the §6 format (``dataset_io``) and the generator (``generate``).

Only the format is imported here; ``grasp_demo.data.generate`` pulls in the renderer and is imported
on demand.
"""

from .dataset_io import (
                         DatasetError,
                         Record,
                         load_dataset,
                         load_views,
                         read_manifest,
                         record_from_dict,
                         write_dataset,
)

__all__ = ["DatasetError", "Record", "load_dataset", "load_views", "read_manifest",
           "record_from_dict", "write_dataset"]

"""Run-record tooling: the recorder and the record format (``record``), a run rebuilt from its record
(``reconstruct``), and one module per tool: ``inspection`` (dmpc inspect), ``republish`` (dmpc replay),
``check`` (dmpc replay --check), ``resolve`` (dmpc replay --zone/--step/--iteration).

Imports ``dmpc.coordinator.engine`` and ``closed_loop``; never ``dmpc.coordinator.process`` (which
imports this package inside its functions: the recorder, and the reconstruction for --resume)."""

"""A small, crash-safe DAG engine over versioned on-disk artifacts.

The engine knows nothing of robots, images or neural fields: a project declares
:class:`Stage` objects (inputs, params, outputs, ``run(ctx)``), and the engine decides
what is stale, where outputs go, and how versions are kept, cached, locked and compared.
"""

from pipeline.context import Context
from pipeline.errors import ConfigError, DagError, PipelineError, StageFailed
from pipeline.spec import Stage

__all__ = ["Context", "ConfigError", "DagError", "PipelineError", "Stage", "StageFailed"]

"""During a run: the fused tip estimate, the tracking status and the supervisor's mode to 3D Slicer
(or any OpenIGTLink client) once per frame-rate control step, stamped with unix time as OpenIGTLink
expects. Started by a scenario's `[igtl]` table or `needle run --igtl-port N`."""
from __future__ import annotations

import time

from needle.drivers.igtl.server import IgtlServerConfig, TipPublisher


class RunStream:
    def __init__(self, config: IgtlServerConfig, needle_direction=None):
        self.publisher = TipPublisher(config)
        self.needle_direction = needle_direction

    @property
    def port(self) -> int:
        return self.publisher.port

    def publish(self, step) -> None:
        """`step`: control.controller.PlanStep (duck-typed: mode, estimate)."""
        stamp = time.time()
        estimate = step.estimate
        if estimate is not None:
            self.publisher.publish_tip(estimate.tip_position, estimate.status, direction=self.needle_direction,
                                       timestamp=stamp)
        else:
            self.publisher.publish_status("no estimate", timestamp=stamp)
        self.publisher.publish_status(step.mode.value, device=self.publisher.config.mode_device, timestamp=stamp)

    def close(self) -> None:
        self.publisher.close()

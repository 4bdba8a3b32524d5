"""A real service (shared.runtime) for bus tests: every typed message it receives
on its vehicle is republished, re-validated, on ``TREPANG_ECHO_OUT_VEHICLE``.

Run: ``python -m tests.shared.echo_peer`` with the usual TREPANG_* environment.
"""

from __future__ import annotations

import sys
from typing import ClassVar

from shared import topics as t
from shared.bus import open_bus
from shared.runtime import Service, run_service
from shared.settings import ServiceSettings
from tests.shared.samples import streamed_topics, suffix


class EchoSettings(ServiceSettings):
    SERVICE_NAME: ClassVar[str] = "echo"
    out_vehicle: str = "echo_out"


class EchoService(Service):
    Settings = EchoSettings

    def start(self) -> None:
        self.out = open_bus(self.settings.bus, self.settings.out_vehicle, "echo_out")
        self.received = 0
        for topic in streamed_topics():
            if topic is t.STATS:
                continue  # our own stats would echo back into the test's stats stream
            pub = self.out.publisher(topic, *suffix(topic))
            if topic.kind == "image":
                self.bus.subscribe(topic, self._image(pub), *suffix(topic))
            else:
                self.bus.subscribe(topic, self._json(pub), *suffix(topic))

    def _json(self, pub):
        def forward(msg):
            self.received += 1
            pub.put(msg)
        return forward

    def _image(self, pub):
        def forward(header, data):
            self.received += 1
            pub.put_image(header, data)
        return forward

    @classmethod
    def add_arguments(cls, parser):
        parser.add_argument("--out-vehicle", help="vehicle id to echo onto (TREPANG_ECHO_OUT_VEHICLE)")

    @classmethod
    def settings_overrides(cls, args):
        return {"out_vehicle": args.out_vehicle} if args.out_vehicle else {}

    def stats_detail(self):
        return {"received": self.received}

    def close(self) -> None:
        self.out.close()


if __name__ == "__main__":
    sys.exit(run_service(EchoService))

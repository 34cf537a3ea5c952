"""A simulated Spot that serves Boston Dynamics' own gRPC API, backed by the MuJoCo simulation.

The unmodified bosdyn-client talks to it over TLS exactly as to a robot (``camteleop sim-spot``). Importing this
package needs the ``spot`` extra (bosdyn-api, grpcio, cryptography) and the ``sim`` extra (MuJoCo); nothing
else in camteleop imports it.

Modules: :mod:`.certs` (CA and ``*.spot.robot`` certificate), :mod:`.robot` (the simulated robot: physics
thread, power, arm controller, onboard IK), :mod:`.grasp` (``PickObjectInImage``), :mod:`.leases`,
:mod:`.estop`, :mod:`.services` (the servicers) and :mod:`.server` (:class:`SimSpotServer`).
"""

from camteleop.errors import require

for _module in ("bosdyn.api", "bosdyn.client", "grpc", "cryptography"):
    require(_module, "spot")

from camteleop.robots.spot_server.certs import TlsFiles, make_tls_files  # noqa: E402
from camteleop.robots.spot_server.robot import SimSpotOptions, SimulatedSpot, SpotSnapshot  # noqa: E402
from camteleop.robots.spot_server.server import SimSpotServer  # noqa: E402

__all__ = ["SimSpotOptions", "SimSpotServer", "SimulatedSpot", "SpotSnapshot", "TlsFiles", "make_tls_files"]

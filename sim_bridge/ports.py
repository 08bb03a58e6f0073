"""UDP ports of emulator instances on 127.0.0.1 (no dependencies: the launcher imports it).

Instances 0..39 use PX4 SITL's convention exactly: the API (companion) link binds 14580+i and
sends to 14540+i. That scheme cannot go further: instance 40 would bind 14620 = 14540+80 and
send to 14580 = instance 0's bind port. Instances 40..254 therefore use a second range: the
API link binds 16500+i (16540..16754) and sends to 15500+i (15540..15754). The GCS link binds
18570+i for every instance (18570..18824, distinct from all of the above).

=========  ==============  ===============  ===============
instance   API bind        API target       GCS bind
=========  ==============  ===============  ===============
0..39      14580+i         14540+i          18570+i
40..254    16500+i         15500+i          18570+i
=========  ==============  ===============  ===============
"""

from __future__ import annotations

PX4_INSTANCES = 40  # instances 0..PX4_INSTANCES-1 use PX4 SITL's ports
MAX_INSTANCE = 254  # sysid = instance + 1 <= 255
API_BIND_BASE = 14580
API_TARGET_BASE = 14540
API_BIND_BASE_HIGH = 16500  # instance i >= 40 binds 16500 + i
API_TARGET_BASE_HIGH = 15500  # ... and sends to 15500 + i
GCS_BIND_BASE = 18570


def api_ports(instance: int) -> tuple[int, int]:
    """(bind port, target port) of ``instance``'s API link on 127.0.0.1: (14580+i, 14540+i)
    for i < 40 (PX4 SITL), (16500+i, 15500+i) for 40 <= i <= 254. ValueError outside 0..254."""
    if not 0 <= instance <= MAX_INSTANCE:
        raise ValueError(f"instance {instance} out of range [0, {MAX_INSTANCE}]")
    if instance < PX4_INSTANCES:
        return API_BIND_BASE + instance, API_TARGET_BASE + instance
    return API_BIND_BASE_HIGH + instance, API_TARGET_BASE_HIGH + instance


def api_target_port(instance: int) -> int:
    """Where ``instance``'s API link sends (the companion's ``udpin://`` port)."""
    return api_ports(instance)[1]


def api_bind_port(instance: int) -> int:
    """Where ``instance``'s API link listens (a client's ``udpout:`` port)."""
    return api_ports(instance)[0]


def gcs_bind_port(instance: int) -> int:
    """Where ``instance``'s GCS link listens: 18570+i."""
    return GCS_BIND_BASE + instance

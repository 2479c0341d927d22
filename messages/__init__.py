"""dmpc.messages: the bus contract — key expressions, message models, the msgpack codec.

Every process imports it; it imports no other part of dmpc (nor zenoh: keys are plain strings).

    keys = BusKeys(building_prefix("six_rooms"))
    session.put(keys.zone_cca("room1"), encode(ZoneCca(...)))
    message = safe_decode(sample.payload, counter, str(sample.key_expr),
                          expected_kind=keys.parse(str(sample.key_expr)).kind)
"""

from .codec import ARRAY_EXT_TYPE, REASON_KINDS, MessageRejected, ReasonKind, check_length, check_shape, decode, encode, pack, unpack
from .keys import ANY, BusKeys, KeyKind, ParsedKey, building_prefix, new_incarnation
from .models import (
    COORDINATOR_SENDER,
    MESSAGE_TYPES,
    PLANT_SENDER,
    SCHEMA_VERSION,
    AdmmSettings,
    BusMessage,
    CoordinatorIteration,
    CostGradients,
    Message,
    PlantForecast,
    PlantHistoryRequest,
    PlantMeasurement,
    PlantSignals,
    PlantStateRequest,
    PlantTrigger,
    RegisterReply,
    RegisterRequest,
    RoomMeasurement,
    RoomSignals,
    RunControl,
    StepStart,
    ZoneCca,
    ZonePlan,
    ZoneTemperature,
)
from .rejections import RejectionCounter, safe_decode
from .schema import message_json_schema

__all__ = [
    "ANY",
    "ARRAY_EXT_TYPE",
    "COORDINATOR_SENDER",
    "MESSAGE_TYPES",
    "PLANT_SENDER",
    "REASON_KINDS",
    "SCHEMA_VERSION",
    "AdmmSettings",
    "BusKeys",
    "BusMessage",
    "CoordinatorIteration",
    "CostGradients",
    "KeyKind",
    "Message",
    "MessageRejected",
    "ParsedKey",
    "PlantForecast",
    "PlantHistoryRequest",
    "PlantMeasurement",
    "PlantSignals",
    "PlantStateRequest",
    "PlantTrigger",
    "ReasonKind",
    "RegisterReply",
    "RegisterRequest",
    "RejectionCounter",
    "RoomMeasurement",
    "RoomSignals",
    "RunControl",
    "StepStart",
    "ZoneCca",
    "ZonePlan",
    "ZoneTemperature",
    "building_prefix",
    "check_length",
    "check_shape",
    "decode",
    "encode",
    "message_json_schema",
    "new_incarnation",
    "pack",
    "safe_decode",
    "unpack",
]

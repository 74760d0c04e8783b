"""
The camera subscription with the events the node counts on: incompatible QoS, lost messages.

The DDS sample-lost status (``message_lost``) reports messages the middleware saw but never
delivered, e.g. fragments of large best-effort frames that did not all arrive, or samples a
full reader history pushed out; rmw_fastrtps_cpp (Jazzy) reports it. An RMW without it
raises ``UnsupportedEventTypeError``; the subscription is then made without the event, and
losses are told from stamp gaps only (``lost_by_middleware`` is absent from /diagnostics).
"""

from __future__ import annotations

from typing import Any, Callable

from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError


def subscribe_camera(node: Any, msg_type: Any, topic: str, callback: Callable, profile: Any,
                     group: Any, on_incompatible_qos: Callable | None,
                     on_lost: Callable[[int], None]) -> tuple[Any, bool]:
    """
    Subscribe; return the subscription and whether the middleware reports lost messages.

    ``on_lost`` gets the number of messages lost since its previous call.
    """
    def lost(info: Any) -> None:
        on_lost(int(info.total_count_change))

    for message_lost in (lost, None):
        events = SubscriptionEventCallbacks(incompatible_qos=on_incompatible_qos,
                                            message_lost=message_lost)
        try:
            sub = node.create_subscription(msg_type, topic, callback, profile,
                                           callback_group=group, event_callbacks=events)
        except UnsupportedEventTypeError:
            continue
        return sub, message_lost is not None
    raise AssertionError('unreachable: a subscription without message_lost always works')

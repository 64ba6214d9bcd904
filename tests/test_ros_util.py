"""packitin_sim.ros_util.LatchedSubscription on real DDS: it makes its reader again while
nothing has arrived, and is a plain subscription once a message has."""

from __future__ import annotations

import time

from std_msgs.msg import String

from packitin_sim.ros_util import LATCHED, LatchedSubscription

TOPIC = "/latched_subscription_test"


def test_a_latched_subscription_resubscribes_until_its_first_message(in_process_graph):
    graph = in_process_graph
    node = graph.create_node("latched_subscriber")
    received = []
    sub = LatchedSubscription(node, String, TOPIC, received.append, retry_period=0.3)
    graph.wait_for(lambda: sub.resubscriptions >= 2, 10.0, "two resubscriptions")
    assert not received and not sub.received

    publisher = graph.create_node("latched_publisher").create_publisher(String, TOPIC, LATCHED)
    publisher.publish(String(data="first"))  # before or after the reader matches: latched
    graph.wait_for(lambda: received, 20.0, "the latched message")
    assert [m.data for m in received] == ["first"]

    count = sub.resubscriptions
    time.sleep(1.0)  # three retry periods
    assert sub.resubscriptions == count, "it resubscribed after its first message"
    publisher.publish(String(data="second"))
    graph.wait_for(lambda: len(received) == 2, 10.0, "the live message")
    assert [m.data for m in received] == ["first", "second"]


def test_a_sample_latched_before_the_subscription_arrives_without_a_resubscription(
        in_process_graph):
    graph = in_process_graph
    publisher = graph.create_node("early_publisher").create_publisher(String, TOPIC, LATCHED)
    publisher.publish(String(data="already there"))
    received = []
    sub = LatchedSubscription(graph.create_node("late_subscriber"), String, TOPIC,
                              received.append, retry_period=30.0)
    graph.wait_for(lambda: received, 20.0, "the latched message")
    assert [m.data for m in received] == ["already there"] and sub.resubscriptions == 0

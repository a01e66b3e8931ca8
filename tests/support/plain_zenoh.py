"""The opening of the zenoh-only programs the tests run as `python -I -c …` (what a subscriber
outside lvmd writes): zenoh and the standard library, a peer session to argv[1] with multicast
scouting off; argv[2] is the site. The program goes on from `session` and `lock`."""

PEER_SESSION = r"""
import json, sys, threading, time
import zenoh

endpoint, site = sys.argv[1], sys.argv[2]
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(conf)
lock = threading.Lock()
"""

"""A client of the link nobody here wrote the transport of: the PyPI `eclipse-zenoh` joins a
split run's Zenoh network as a third peer, subscribes to one of the link's keys and writes every
sample it receives (payload and attachment, in hex) as one JSON line to a file.

    python link_client.py ENDPOINT KEY OUT SECONDS

It prints `ready` once its subscriber is declared, and ends after SECONDS or once no sample
came for two seconds after the first.
"""

import json
import sys
import threading
import time

import zenoh


def main() -> None:
    endpoint, key, out, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    lock = threading.Lock()
    samples = []
    last = [None]

    def on_sample(sample: "zenoh.Sample") -> None:
        attachment = sample.attachment
        with lock:
            samples.append(
                {
                    "key": str(sample.key_expr),
                    "payload": sample.payload.to_bytes().hex(),
                    "attachment": attachment.to_bytes().hex() if attachment is not None else None,
                }
            )
            last[0] = time.monotonic()

    peer = zenoh.open(conf)
    subscriber = peer.declare_subscriber(key, on_sample)
    print("ready", flush=True)
    began = time.monotonic()
    while time.monotonic() - began < seconds:
        time.sleep(0.05)
        with lock:
            if last[0] is not None and time.monotonic() - last[0] > 2.0:
                break
    subscriber.undeclare()
    peer.close()
    with open(out, "w") as f:
        for s in samples:
            f.write(json.dumps(s) + "\n")


if __name__ == "__main__":
    main()

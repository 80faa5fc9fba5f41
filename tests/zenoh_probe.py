"""A hostile zenoh peer for the security tests, run as its own process.

It knows only what docs/operator.md and docs/protocol.md publish (the endpoints and the
key expressions) and uses a plain ``import zenoh`` session, no project code:

    python tests/zenoh_probe.py '<json spec>'

spec: ``endpoint`` (connected to), ``tls`` (null: the endpoint as given, no TLS files;
or ``{"ca": path, "cert": path|null, "key": path|null}``), ``wait_link_s`` (how long to
wait for a link to a peer), ``actions``: a list of ``{"op": "get", "key": k,
"payload": text}`` or ``{"op": "put", "key": k, "hex": payload-as-hex}``. Prints one JSON
line: ``{"linked": bool, "results": [[reply payloads...] or "sent", ...]}``.
"""

from __future__ import annotations

import json
import sys
import time

import zenoh


def main(spec: dict) -> dict:  # type: ignore[type-arg]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([spec["endpoint"]]))
    tls = spec.get("tls")
    if tls:
        t = {"root_ca_certificate": tls["ca"], "verify_name_on_connect": False}
        if tls.get("cert"):
            t.update(connect_certificate=tls["cert"], connect_private_key=tls["key"],
                     enable_mtls=True)
        conf.insert_json5("transport/link/tls", json.dumps(t))
    s = zenoh.open(conf)
    try:
        deadline = time.monotonic() + float(spec.get("wait_link_s", 3.0))
        linked = False
        while time.monotonic() < deadline:
            if list(s.info.peers_zid()):
                linked = True
                time.sleep(0.3)  # let the declarations arrive
                break
            time.sleep(0.05)
        results: list[object] = []
        for a in spec["actions"]:
            if a["op"] == "get":
                replies = s.get(a["key"], payload=a.get("payload", ""), timeout=1.0)
                results.append([r.ok.payload.to_string() for r in replies if r.ok is not None])
            else:
                for _ in range(int(a.get("repeat", 1))):
                    s.put(a["key"], bytes.fromhex(a["hex"]))
                    time.sleep(0.001)
                results.append("sent")
        time.sleep(0.2)  # let the puts leave before the session closes
        return {"linked": linked, "results": results}
    finally:
        s.close()


if __name__ == "__main__":
    print(json.dumps(main(json.loads(sys.argv[1]))), flush=True)

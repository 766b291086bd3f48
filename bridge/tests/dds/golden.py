"""Checks golden CDR payloads with pycdr2 (an encoder nobody here wrote).

Usage: golden.py CASES.json — CASES is [{"name", "type", "fields", "hex"}]; for each,
pycdr2 serializes the fields (XCDR1, little endian) and must give exactly the hex, and
deserializing the hex must give the fields back. Prints a JSON report; exit 1 on a
mismatch."""
import json
import math
import os
import sys

os.environ["PX4_TYPES_BACKEND"] = "pycdr2"

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from pycdr2._support import Endianness  # noqa: E402
import px4_types  # noqa: E402


def same(a, b):
    if isinstance(a, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        if a is None or b is None:
            return a is None and b is None
        return (math.isnan(a) and math.isnan(b)) or abs(a - b) <= 1e-6 * max(1.0, abs(a))
    return a == b


def main():
    cases = json.load(open(sys.argv[1]))
    report = {"checked": 0, "errors": []}
    for c in cases:
        t = px4_types.TYPES[c["type"]]
        want = bytes.fromhex(c["hex"])
        ours = px4_types.build(c["type"], c["fields"]).serialize(endianness=Endianness.Little, use_version_2=False)
        if ours != want:
            report["errors"].append({"name": c["name"], "pycdr2": ours.hex(), "golden": c["hex"]})
            continue
        back = px4_types.to_json(t.deserialize(want))
        for k, v in c["fields"].items():
            if not same(v, back[k]):
                report["errors"].append({"name": c["name"], "field": k, "want": v, "got": back[k]})
        if t.__dataclass_fields__.keys() != c["fields"].keys():
            report["errors"].append({"name": c["name"], "fields": "set differs from the IDL"})
        report["checked"] += 1
    print(json.dumps(report))
    sys.exit(1 if report["errors"] else 0)


main()

"""Install the Python packages the tests use, if they are missing."""
import importlib.util
import subprocess
import sys

NEEDED = {"pymavlink": "pymavlink==2.4.50", "mcap": "mcap==1.6.0",
          "websockets": "websockets==17.4", "foxglove_schemas_protobuf": "foxglove-schemas-protobuf==0.4.0",
          # mocap/tests: independent NatNet and Qualisys RT clients (motioncapture needs numpy).
          "natnet": "natnet==0.3.0", "motioncapture": "motioncapture==1.1", "numpy": "numpy==2.4.6",
          "qtm_rt": "qtm-rt==3.1.0",
          # bridge/tests/dds_*: Cyclone DDS peer and pycdr2 golden CDR checks.
          "cyclonedds": "cyclonedds==11.0.1", "pycdr2": "pycdr2==1.0.0"}

missing = [spec for mod, spec in NEEDED.items() if importlib.util.find_spec(mod) is None]
if missing:
    print("installing", " ".join(missing), flush=True)
    subprocess.check_call([sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check", *missing])

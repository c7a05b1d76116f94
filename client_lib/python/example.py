#!/usr/bin/env python3
"""Example: check image quality, read the stage, and print what the control server reports;
with --pick-and-place DX,DY also pick a part and place it DX, DY um away (docs/tasks-handling.md).

    SEMSERVO_PYTHON_PATH=build/python python3 client_lib/python/example.py \
        --server 127.0.0.1:7002 --key ops.key [--pick-and-place 20,0]
"""
import argparse

from semservo_client import Client, state_name


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", default="127.0.0.1:7002")
    ap.add_argument("--key", help="pre-shared key file (default: $SEMSERVO_KEY_FILE)")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--pick-and-place", metavar="DX,DY", help="also run pick-and-place to this displacement (um)")
    a = ap.parse_args()
    with Client(a.server, key_file=a.key) as c:
        st = c.status()
        print(f"{st.software}: {st.frames_received} frames received at {st.frame_rate_hz:.1f} Hz")
        header, payload = c.grab()
        print(f"frame {header.sequence}: {header.width}x{header.height}, {header.pixel_size_nm:.2f} nm/px")

        def show(p):
            if p.frame_sequence:
                print(f"  frame {p.frame_sequence}: SNR {p.metrics['snr_db']:.1f} dB")

        r = c.run("quality-monitor", frames=a.frames, on_progress=show)
        print(f"quality-monitor {state_name(r.state)}: mean SNR {r.metrics['snr_db_mean']:.1f} dB "
              f"over {r.frames_used} frames; run directory {r.run_dir}")
        if a.pick_and_place:
            dx, dy = (float(v) for v in a.pick_and_place.split(","))

            def phase(p):
                print(f"  {p.message}  force {p.metrics.get('force_un', float('nan')):.2f} uN")

            pp = c.pick_and_place(target_dx_um=dx, target_dy_um=dy, on_progress=phase)
            if pp.ok:
                print(f"placed: {pp.placement}")
            else:
                print(f"pick-and-place {pp.state} in {pp.phase or '?'}: {pp.reason}")


if __name__ == "__main__":
    main()

"""Build anny's on-disk cache once (``python -m garverse.body.cache``); ~90 s on a fresh machine."""

import logging
import time


def main() -> None:
    logging.basicConfig(level=logging.INFO)
    t0 = time.perf_counter()
    from garverse.body.anny_body import get_body

    body = get_body()
    print(f"anny ready: {body.num_vertices} vertices, {body.num_bones} bones, {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()

"""FALCON submission entry point: load a decoder bundle and run FALCON's evaluator on it (docs/falcon.md).

    python falcon/submit.py --bundle /decoder --evaluation remote --phase test

``--evaluation remote`` is what EvalAI runs (predictions written to ``$PREDICTION_PATH``); ``local`` scores the
minival files under ``$EVAL_DATA_PATH`` and prints FALCON's metrics.
"""

from __future__ import annotations

import argparse


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", required=True, help="decoder bundle written by <Decoder>.save(dir)")
    ap.add_argument("--evaluation", choices=("local", "remote"), default="local")
    ap.add_argument("--phase", choices=("minival", "test"), default="minival")
    ap.add_argument("--batch-size", type=int, default=1)
    a = ap.parse_args(argv)

    from falcon_challenge.evaluator import FalconEvaluator

    from vla_bridge.falcon import load_decoder

    decoder = load_decoder(a.bundle, batch_size=a.batch_size)
    evaluator = FalconEvaluator(eval_remote=a.evaluation == "remote", split=decoder.dataset, dataloader_workers=0)
    print(evaluator.evaluate(decoder, phase=a.phase))


if __name__ == "__main__":
    main()

"""Held-in retrieval of saved encoders on the demos of a dataset (statistics and retrieval on the same demos).

    robomutual pretrain --datasets='[data/ambiguous_96px]' --steps=300 --bf16=true --channels_last=true \\
        --preload=true --num_workers=0 --recipe=decisionnce --output_dir=/tmp/pt_paper_aug
    robomutual pretrain ... --steps=200 --recipe=decisionnce --brightness=0.0 --crop_scale_min=0.8 --output_dir=/tmp/pt_mild_aug
    python benchmarks/in_domain_retrieval.py /tmp/pt_paper_aug/encoder /tmp/pt_mild_aug/encoder

Prints visual->text top-1 raw and after centralize, and text->visual top-1 after centralize, per encoder.
"""

from __future__ import annotations

import argparse

import torch

from robomutual.embed import embed_dataset
from robomutual.encoders import MultimodalEncoder
from robomutual.gap import GapStats, centralize, retrieval_accuracy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("encoders", nargs="+")
    p.add_argument("--dataset", default="data/ambiguous_96px")
    args = p.parse_args()
    torch.set_num_threads(2)
    for folder in args.encoders:
        emb = embed_dataset(MultimodalEncoder.load(folder), args.dataset, paraphrases=False)
        stats = GapStats.fit(emb.visual, emb.text)
        raw = retrieval_accuracy(emb.visual, emb.text, emb.visual_task, emb.text_task)
        col = retrieval_accuracy(centralize(emb.visual, stats.visual_mean), centralize(emb.text, stats.text_mean),
                                 emb.visual_task, emb.text_task)
        print(f"{folder}: V->T top-1 raw {raw['visual_to_text']['top1']:.3f}, centralize "
              f"{col['visual_to_text']['top1']:.3f}; T->V top-1 centralize {col['text_to_visual']['top1']:.3f}")


if __name__ == "__main__":
    main()

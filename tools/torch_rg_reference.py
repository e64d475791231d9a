"""The referential game of spec §3.4 / §4.3–4.4 / §5.3–5.5 in PyTorch, on stimuli dumped by ether.

It answers one question: does the spec's game, built from the PyTorch peer's modules (the
paper-size speaker with the semantic prior, the listener, the impatient hinge and the lazy loss),
behave like ether's on the same stimuli? Usage (venv of ../shared/peers/README.md):

    cargo run --release --example rg_dump_stimuli -- expert 1000 10 runs/stimuli.u8
    python tools/torch_rg_reference.py runs/stimuli.u8 --epochs 10 --threads 2

It trains as `ether rg` does: batches of 32 targets, K = 31 distractors from the train split,
validation with K = 7 from val ∪ train, greedy one-hot messages in eval mode, the decision at the
message length, Adam 3e-4 / eps 1e-16, blur with p 0.5 (σ ~ U[0.1, 2] per 3-channel frame, 5×5,
reflect padding). Colour jitter, affine, co-occurrence and the supervised path are left out.
"""
import argparse
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stimuli", help="raw bytes [N, 12, 56, 56] from examples/rg_dump_stimuli.rs")
    ap.add_argument("--peers", default=os.path.join(here, "..", "..", "shared", "peers"),
                    help="folder holding torch_peer.py")
    ap.add_argument("--train-frac", type=float, default=0.75)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--blur-p", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    sys.path.insert(0, a.peers)
    import torch_peer as P  # noqa: E402  (the peer's modules and losses)

    torch.manual_seed(a.seed)
    torch.set_num_threads(a.threads)
    per = 12 * 56 * 56
    raw = np.fromfile(a.stimuli, dtype=np.uint8)
    if raw.size == 0 or raw.size % per:
        sys.exit(f"{a.stimuli}: {raw.size} bytes is not a whole number of [12, 56, 56] stimuli")
    x_all = torch.from_numpy(raw.reshape(-1, 12, 56, 56).astype(np.float32) / 255.0)
    n = x_all.shape[0]
    n_train = int(a.train_frac * n)
    rng = np.random.default_rng(a.seed)

    def blur(x):
        if rng.random() >= a.blur_p:
            return x
        frames = []
        for f in range(4):
            s = rng.uniform(0.1, 2.0)
            k = torch.exp(-((torch.arange(5) - 2.0) ** 2) / (2 * s * s))
            k = k / k.sum()
            fr = F.pad(x[3 * f:3 * f + 3].unsqueeze(0), (2, 2, 2, 2), mode="reflect")
            fr = F.conv2d(fr, k.view(1, 1, 1, 5).expand(3, 1, 1, 5), groups=3)
            fr = F.conv2d(fr, k.view(1, 1, 5, 1).expand(3, 1, 5, 1), groups=3)
            frames.append(fr[0])
        return torch.cat(frames, 0)

    def assemble(targets, pool, k):
        sx, st, lab = [], [], []
        for t in targets:
            sx.append(blur(x_all[t]))
            cand = [int(c) + 1 if c >= t else int(c) for c in rng.choice(pool - 1, size=k, replace=False)]
            pos = int(rng.integers(0, k + 1))
            cand.insert(pos, int(t))
            lab.append(pos)
            st.extend(blur(x_all[c]) for c in cand)
        return torch.stack(sx), torch.stack(st), torch.tensor(lab)

    def decisions(scores, ids):
        eos = ids == P.EOS
        length = torch.where(eos.any(1), eos.float().argmax(1), torch.full((ids.shape[0],), 9))
        return scores[torch.arange(ids.shape[0]), length].argmax(-1)

    speaker = P.Speaker(P.Encoder())
    listener = P.Listener()
    opt = torch.optim.Adam(list(speaker.parameters()) + list(listener.parameters()), lr=3e-4, eps=1e-16)
    print(f"{n} stimuli ({n_train} train), torch {torch.__version__}, {a.threads} threads", flush=True)
    for epoch in range(1, a.epochs + 1):
        t0 = time.time()
        speaker.train()
        listener.train()
        order = rng.permutation(n_train)
        ok = seen = batches = 0
        loss_sum = 0.0
        for i in range(0, n_train - 1, 32):
            tg = order[i:i + 32]
            if len(tg) < 2:
                continue
            sx, st, lab = assemble(tg, n_train, 31)
            out = speaker(sx)
            sc = listener(out["onehots"], st, len(tg))
            loss = P.impatient_hinge(sc, lab)
            if seen and ok / seen > 0.1:
                loss = loss + P.LAZY_FACTOR * P.lazy_loss(out["logp"])
            opt.zero_grad()
            loss.backward()
            opt.step()
            ok += (decisions(sc.detach(), out["ids"]) == lab).sum().item()
            seen += len(tg)
            batches += 1
            loss_sum += loss.item()
        train_acc = ok / seen
        speaker.eval()
        listener.eval()
        ok = seen = 0
        msgs = set()
        with torch.no_grad():
            val = np.arange(n_train, n)
            rng.shuffle(val)
            for i in range(0, len(val) - 1, 32):
                tg = val[i:i + 32]
                if len(tg) < 2:
                    continue
                sx, st, lab = assemble(tg, n, 7)
                out = speaker(sx)
                sc = listener(F.one_hot(out["ids"], P.VOCAB).float(), st, len(tg))
                ok += (decisions(sc, out["ids"]) == lab).sum().item()
                seen += len(tg)
                msgs.update(tuple(r) for r in out["ids"].tolist())
        first = len({m[0] for m in msgs})
        print(f"epoch {epoch}: train acc {train_acc:.3f} (loss {loss_sum / batches:.4f}) | val acc {ok / seen:.3f} "
              f"({len(msgs)} distinct messages of {seen}, {first} first tokens) [{time.time() - t0:.0f}s]", flush=True)


if __name__ == "__main__":
    main()

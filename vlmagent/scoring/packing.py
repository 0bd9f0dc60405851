"""One packed row per state for the ``"prefix"`` scoring path: ids, positions and the 4D
tree-attention mask.

The A prompts of a state share a token prefix (image + state prompt + assistant header +
action template; :func:`~vlmagent.models.rows.shared_prefix_length`). Each state is ONE
packed row: the prefix once, then the A continuations one after another, scored in a
single forward ("tree attention": a 4D mask lets an action's tokens see the prefix and
their own earlier tokens only; explicit ``position_ids`` restart at the prefix length
for every action). Nothing is run or stored per action, so the cost is about that of one
prompt per state. Gradients flow through the shared prefix. (An earlier version ran the
prefix with a KV cache and the continuations in a second call; one pass is 1.2x faster
on the rollout at 1M parameters, no cache needed.)

What the packed row must reproduce beyond the causal mask, per family (the full path
leaves it to the model's own forward, given the per-token modality types):

- Multimodal RoPE (Qwen2-VL, Qwen2.5-VL, Qwen3-VL): positions are 3-D (temporal, height,
  width). The prefix's come from the model's ``get_rope_index`` (an image's tokens get
  their grid coordinates; the text after it continues at max + 1 in all three); every
  action's continuation then restarts at the prefix's largest position + 1, in all three
  components alike, instead of at the prefix's token count (which is what 1-D models
  use and is wrong here: an image of h x w merged patches advances positions by
  max(h, w), not by h * w). They go to the model as ``position_ids`` of shape (3, B, L)
  with the 4D mask: its text model uses explicit 3-D positions as given and returns a
  prepared 4D mask unchanged (a 4th leading row, "text positions", is only read to
  build masks from packed 2-D position ids, which a 4D mask makes moot).
- Bidirectional image attention (Gemma 3): tokens of one image also see the image's
  later tokens, as ``token_type_ids`` make the model's own mask do.
- Sliding-window layers (Gemma 3; Qwen-VL with ``use_sliding_window``): a prepared 4D
  mask would be used as-is for every layer, so the text model gets a dict
  ``{"full_attention": mask, "sliding_attention": mask within the window}`` (the form
  the model's own mask mapping has), the window counted in unpacked positions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from vlmagent.errors import VlmAgentError
from vlmagent.models.families import Family
from vlmagent.models.rows import shared_prefix_length
from vlmagent.scoring.encoding import EncodedStates
from vlmagent.scoring.model import ModelParts


@dataclass
class PackedRows:
    """B states' packed rows (:meth:`RowPacker.pack`), on the CPU."""

    rows: list[list[int]]
    plen: list[int]
    ids: torch.Tensor  # (B, L)
    pos: torch.Tensor  # (B, L) positions, restarting at the prefix length per action
    segment: torch.Tensor  # (B, L) -2 prefix, a on action a's continuation, -1 padding
    rope_pos: torch.Tensor  # (B, L), or (3, B, L) for M-RoPE
    targets: torch.Tensor  # (4, N) per scored token: state, source position, target, row
    has_images: bool


def check_prefix_attention(text_cfg: Any) -> None:
    """Refuse the packed prefix path on an attention kernel that cannot take its 4D
    tree mask: FlashAttention (``attn_implementation="flash_attention_2"``, or 3)
    takes only a 2D padding mask, so the actions' continuations would see each other
    and the scores would be silently wrong. The text model's setting is what counts
    (the vision tower gets no mask from us); transformers copies a top-level
    ``attn_implementation`` onto the sub-configs."""
    impl = getattr(text_cfg, "_attn_implementation", None)
    if isinstance(impl, str) and "flash" in impl:
        raise VlmAgentError(
            f"prefix scoring needs a 4D attention mask, which attn_implementation="
            f"{impl!r} cannot take; use --scoring full, or load the model with "
            "attn_implementation='sdpa'"
        )


def _same_image(ids: torch.Tensor, image_token_id: int) -> torch.Tensor:
    """(B, L, L) True where query and key are tokens of the same image: each run of
    image tokens is one image (as Gemma 3's ``get_block_sequence_ids_for_mask``)."""
    img = ids == image_token_id  # (B, L)
    starts = img & ~torch.nn.functional.pad(img, (1, 0))[:, :-1]
    block = torch.where(img, starts.long().cumsum(1), 0)  # 1, 2, ... on images, 0 else
    return (block[:, :, None] == block[:, None, :]) & (block[:, :, None] > 0)


def _layer_masks(allowed: torch.Tensor, pos: torch.Tensor, text_cfg: Any, dtype: torch.dtype,
                 dev: torch.device) -> Any:
    """The additive 4D mask (B, 1, L, L), or one per layer type when the text model
    has sliding-window layers: a prepared 4D mask is used as-is for every layer, so
    the window (``key > query - window`` in the model's masks) is applied here, on
    the unpacked positions ``pos`` (B, L)."""
    def additive(ok: torch.Tensor) -> torch.Tensor:
        return torch.zeros(ok.shape, dtype=dtype, device=dev).masked_fill(
            ~ok.to(dev), torch.finfo(dtype).min)[:, None]  # (B, 1, L, L)

    types = set(getattr(text_cfg, "layer_types", None) or ())
    window = getattr(text_cfg, "sliding_window", None)
    if "sliding_attention" not in types or not window:
        return additive(allowed)
    if types - {"full_attention", "sliding_attention"}:
        raise VlmAgentError(f"prefix scoring cannot build masks for layer types "
                            f"{sorted(types)}; use --scoring full")
    near = (pos[:, :, None] - pos[:, None, :]) < window  # (B, L, L)
    return {"full_attention": additive(allowed),
            "sliding_attention": additive(allowed & near)}


class RowPacker:
    """Packs encoded states into rows and builds their masks and positions (module doc)."""

    def __init__(self, parts: ModelParts, family: Family, tokenizer: Any) -> None:
        self.parts = parts
        self.family = family
        self.tokenizer = tokenizer

    def pad_id(self) -> int:
        pid = self.tokenizer.pad_token_id
        return int(pid if pid is not None else (self.tokenizer.eos_token_id or 0))

    def pack(self, enc: EncodedStates) -> PackedRows:
        """The packed rows of ``enc``: one per state, [prefix | continuation of action 0 |
        ... of action A-1 | pad]. ``segment`` is -2 on the prefix, the action's index on
        its continuation, -1 on padding; explicit positions restart at the prefix length
        for every action."""
        b_count, a_count = enc.batch_size, enc.num_actions
        plen = [shared_prefix_length(enc, b) for b in range(b_count)]
        rows = [enc.seqs[b][0][:plen[b]] + [t for a in range(a_count)
                                            for t in enc.seqs[b][a][plen[b]:]]
                for b in range(b_count)]
        lmax = max(len(r) for r in rows)
        ids = torch.full((b_count, lmax), self.pad_id(), dtype=torch.long)
        pos = torch.zeros(b_count, lmax, dtype=torch.long)
        segment = torch.full((b_count, lmax), -1, dtype=torch.long)
        tgt_b, tgt_p, tgt_src, tgt_row = [], [], [], []  # one entry per scored action token
        for b in range(b_count):
            p = plen[b]
            ids[b, :len(rows[b])] = torch.tensor(rows[b])
            pos[b, :p] = torch.arange(p)
            segment[b, :p] = -2
            o = p
            for a in range(a_count):
                n = len(enc.seqs[b][a]) - p
                pos[b, o:o + n] = p + torch.arange(n)
                segment[b, o:o + n] = a
                for k in range(enc.act_start[b][a] - p, enc.act_end[b][a] - p):
                    # Continuation token k is predicted by the prefix's last token (k == 0)
                    # or by the continuation's token k - 1.
                    tgt_b.append(b)
                    tgt_p.append(o + k)
                    tgt_src.append(o + k - 1 if k > 0 else p - 1)
                    tgt_row.append(b * a_count + a)
                o += n
        rope_pos = pos
        if self.family.mrope and enc.image_inputs is not None:
            rope_pos = self._mrope_positions(ids, pos, segment, plen, enc.image_inputs)
        targets = torch.tensor([tgt_b, tgt_src, tgt_p, tgt_row], dtype=torch.long)  # (4, N)
        return PackedRows(rows, plen, ids, pos, segment, rope_pos, targets,
                          enc.image_inputs is not None)

    def mask(self, packed: PackedRows) -> Any:
        """The tree-attention mask of packed rows: a token may attend to an earlier token of
        its own segment or to the prefix. The (B, L, L) mask is built where the model runs:
        only the (B, L) rows cross from the host, not B * L^2 mask entries per call."""
        dev = self.parts.device
        lmax = packed.ids.shape[1]
        ids_d, seg_d = packed.ids.to(dev), packed.segment.to(dev)
        query, key = seg_d[:, :, None], seg_d[:, None, :]
        causal = torch.ones(lmax, lmax, dtype=torch.bool, device=dev).tril()
        sees_prefix = (key == -2) & (query != -1)
        same_action = (key == query) & (query >= 0)
        allowed = causal & (sees_prefix | same_action)  # (B, L, L)
        if self.family.bidirectional_image and packed.has_images:
            allowed |= _same_image(ids_d, self.parts.image_token_id())
        allowed |= torch.eye(lmax, dtype=torch.bool, device=dev)  # padding sees itself (no NaN)
        return _layer_masks(allowed, packed.pos.to(dev), self.parts.text_config(),
                            self.parts.dtype, dev)

    def _mrope_positions(self, ids: torch.Tensor, pos: torch.Tensor, segment: torch.Tensor,
                         plen: list[int], images: dict[str, torch.Tensor]) -> torch.Tensor:
        """(3, B, L) M-RoPE positions of the packed rows.

        The prefix (which holds the image) gets the model's own ``get_rope_index``; each
        continuation token k gets ``max(prefix positions) + 1 + k`` in all three
        components, which is what ``get_rope_index`` gives the same token in the action's
        full prompt (text after an image continues at its maximum + 1). Padding: 0.
        """
        b_count, pmax = ids.shape[0], max(plen)
        prefix = ids[:, :pmax]
        in_prefix = (torch.arange(pmax)[None, :] < torch.tensor(plen)[:, None]).long()  # (B, P)
        types = (prefix == self.parts.image_token_id()).long() * in_prefix
        rope, _ = self.parts.decoder().get_rope_index(
            prefix, mm_token_type_ids=types, image_grid_thw=images["image_grid_thw"],
            attention_mask=in_prefix,
        )  # (3, B, P)
        rope = rope.to(pos.device)
        out = torch.zeros(3, b_count, ids.shape[1], dtype=torch.long)
        for b in range(b_count):
            p = plen[b]
            out[:, b, :p] = rope[:, b, :p]
            cont = segment[b] >= 0
            # pos is p + k on continuation token k.
            out[:, b, cont] = (pos[b, cont] - p + rope[:, b, :p].max() + 1)[None]
        return out

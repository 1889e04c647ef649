"""A SpatialLM-compatible host causal LM on transformers' Qwen2 (the project's reference host).

It follows SpatialLM's forward contract (``SpatialLMQwenForCausalLM``) so the plugin can be tested on it and
then used unchanged on the real classes:

- two extra submodules, ``point_backbone`` (a point encoder returning a token tensor (n_tokens, C)) and
  ``point_proj`` (``nn.Linear(C, hidden)`` or ``Linear-GELU-Linear``);
- ``forward(..., labels=None, point_clouds=None, **loss_kwargs)`` where ``point_clouds`` is (B, N, 3 + F): per
  sample, rows holding a NaN are dropped, ``cols 0:3`` are integer grid coordinates, ``cols 3:`` the float point
  attributes, passed whole as ``feat`` (``coord = cols 3:6``);
- one backbone call per scene with ``batch`` all zeros, the backbone cast to float32 on every call, tokens cast to
  the LLM dtype before the projector;
- the point tokens replace the span between the single ``<|point_start|>`` and ``<|point_end|>`` tokens; labels
  over that span are -100;
- point clouds are used only on the prefill step (``input_ids.shape[1] != 1`` or training).

Where SpatialLM relies on transformers internals that changed between releases, this host is written to work on
both transformers 4.4x and 5.x: its ``prepare_inputs_for_generation`` rebuilds the attention mask over the inserted
point tokens exactly, so batched ``generate`` over scenes with different token counts is also correct here
(SpatialLM's own host is not, see the README).
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any, Dict, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn
from transformers import Qwen2Config, Qwen2ForCausalLM, Qwen2Model
from transformers.modeling_outputs import CausalLMOutputWithPast

IGNORE_INDEX = -100

# transformers 5.x renamed the decoder's ``past_key_values`` to ``cache`` and dropped ``cache_position``.
_DECODER_PARAMS = set(inspect.signature(Qwen2Model.forward).parameters)
_CACHE_KW = "cache" if "cache" in _DECODER_PARAMS else "past_key_values"
_OUTPUT_FIELDS = {f.name for f in dataclasses.fields(CausalLMOutputWithPast)}
_OUTPUT_CACHE = "cache" if "cache" in _OUTPUT_FIELDS else "past_key_values"


class SpatialLMLikeConfig(Qwen2Config):
    """Qwen2 config plus SpatialLM's point fields.

    Extra fields: ``point_backbone`` (a name in :data:`POINT_ENCODERS`), ``point_config`` (the encoder's keyword
    arguments plus ``num_bins``), ``projector`` ("linear" or "mlp"), ``point_start_token_id``,
    ``point_end_token_id``, ``point_token_id``.
    """

    model_type = "spatiallm_rgbb_reference"

    def __init__(
        self,
        point_backbone: str = "sonata_like",
        point_config: Optional[Dict[str, Any]] = None,
        projector: str = "linear",
        point_start_token_id: int = 0,
        point_end_token_id: int = 0,
        point_token_id: int = 0,
        **kwargs: Any,
    ) -> None:
        self.point_backbone = point_backbone
        self.point_config = dict(point_config or {})
        self.point_config.setdefault("num_bins", 1280)
        self.projector = projector
        self.point_start_token_id = point_start_token_id
        self.point_end_token_id = point_end_token_id
        self.point_token_id = point_token_id
        super().__init__(**kwargs)


def _build_encoder(name: str, point_config: Dict[str, Any]) -> nn.Module:
    kwargs = dict(point_config)
    if name == "sonata_like":
        from .sonata_like import SonataLike

        return SonataLike(**kwargs)
    raise ValueError(
        f"unknown point_backbone {name!r} for the reference host; it builds 'sonata_like' (a Utonia-like encoder is "
        "installed with spatiallm_rgbb.swap_backbone, as on the real SpatialLM host)"
    )


def _encoder_width(point_config: Dict[str, Any]) -> int:
    channels = point_config.get("enc_channels")
    if channels is None:
        from .sonata_like import SonataLike
        import inspect

        channels = inspect.signature(SonataLike).parameters["enc_channels"].default
    return int(channels[-1])


class SpatialLMLikeForCausalLM(Qwen2ForCausalLM):
    """SpatialLM-compatible causal LM (see the module docstring for the contract)."""

    config_class = SpatialLMLikeConfig

    def __init__(self, config: SpatialLMLikeConfig) -> None:
        super().__init__(config)
        self.point_backbone = _build_encoder(config.point_backbone, config.point_config)
        width = _encoder_width(config.point_config)
        if config.projector == "linear":
            self.point_proj = nn.Linear(width, config.hidden_size)
        elif config.projector == "mlp":
            self.point_proj = nn.Sequential(nn.Linear(width, width), nn.GELU(), nn.Linear(width, config.hidden_size))
        else:
            raise ValueError(f"projector must be 'linear' or 'mlp', got {config.projector!r}")
        self.post_init()
        # generation bookkeeping: per sample (start position, number of point tokens, prompt length, padded length)
        self._point_spans: Optional[List[Tuple[int, int, int, int]]] = None

    # ----------------------------------------------------------------------------------------- point encoding
    def forward_point_cloud(self, point_cloud: torch.Tensor, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        """Encode one scene.

        Args:
            point_cloud: (N, 3 + F) rows ``[grid(3), feat(F)]``; rows holding a NaN are dropped.
            device, dtype: where and in which dtype the LLM runs.

        Returns:
            (n_tokens, hidden) projected point tokens.
        """
        self.point_backbone.to(torch.float32)
        valid = ~torch.isnan(point_cloud).any(dim=1)
        point_cloud = point_cloud[valid]
        grid = point_cloud[:, :3].int()
        feat = point_cloud[:, 3:].float()
        tokens = self.point_backbone(
            {
                "coord": feat[:, :3].to(device),
                "grid_coord": grid.to(device),
                "feat": feat.to(device),
                "batch": torch.zeros(grid.shape[0], dtype=torch.long, device=device),
            }
        )
        if not isinstance(tokens, torch.Tensor):
            raise TypeError(
                f"point_backbone must return a token tensor (n_tokens, C), got {type(tokens).__name__}; "
                "install encoders that return a point structure with spatiallm_rgbb.swap_backbone"
            )
        return self.point_proj(tokens.to(dtype))

    # ------------------------------------------------------------------------------------------- forward
    def forward(
        self,
        input_ids: Optional[torch.LongTensor] = None,
        attention_mask: Optional[torch.Tensor] = None,
        position_ids: Optional[torch.LongTensor] = None,
        past_key_values: Any = None,
        inputs_embeds: Optional[torch.FloatTensor] = None,
        labels: Optional[torch.LongTensor] = None,
        use_cache: Optional[bool] = None,
        output_attentions: Optional[bool] = None,
        output_hidden_states: Optional[bool] = None,
        return_dict: Optional[bool] = None,
        cache_position: Optional[torch.LongTensor] = None,
        logits_to_keep: int = 0,
        point_clouds: Optional[torch.Tensor] = None,
        cache: Any = None,
        **loss_kwargs: Any,
    ) -> CausalLMOutputWithPast:
        """SpatialLM's forward. ``point_clouds``: (B, N, 3 + F) float, NaN rows are padding.

        ``cache`` is transformers 5's name for ``past_key_values``; either is accepted.
        """
        logits_to_keep = int(loss_kwargs.pop("num_logits_to_keep", logits_to_keep) or 0)
        past_key_values = cache if cache is not None else past_key_values
        if labels is not None and point_clouds is None:
            raise ValueError("labels were given without point_clouds: the host needs the point cloud of every sample")
        if inputs_embeds is None:
            inputs_embeds = self.model.embed_tokens(input_ids)

        spans = None
        uses_points = point_clouds is not None and (input_ids.shape[1] != 1 or self.training)
        if uses_points:  # the prefill (or a training forward): point tokens replace the point pad
            inputs_embeds, attention_mask, spans = self._embed_points(input_ids, inputs_embeds, attention_mask,
                                                                      point_clouds)
            position_ids = None
            cache_position = None
            self._point_spans = spans

        outputs = self.model(**self._decoder_kwargs(
            attention_mask, position_ids, inputs_embeds, use_cache, past_key_values, cache_position,
            output_attentions, output_hidden_states,
        ))
        hidden = outputs.last_hidden_state
        logits = self.lm_head(hidden[:, -logits_to_keep:, :] if logits_to_keep else hidden)

        loss = None
        if labels is not None:
            if spans is not None:
                labels = self._expand_labels(labels, spans, logits.shape[1])
            loss = self._causal_lm_loss(logits, labels, loss_kwargs.get("num_items_in_batch"))

        return CausalLMOutputWithPast(
            loss=loss,
            logits=logits,
            hidden_states=getattr(outputs, "hidden_states", None),
            attentions=getattr(outputs, "attentions", None),
            **{_OUTPUT_CACHE: getattr(outputs, _OUTPUT_CACHE, None)},
        )

    def _embed_points(self, input_ids: torch.Tensor, inputs_embeds: torch.Tensor,
                      attention_mask: Optional[torch.Tensor], point_clouds: torch.Tensor) -> Tuple[Any, Any, Any]:
        """Every scene's point tokens inserted at its prompt's point pad: ``(embeds, attention mask, spans)``."""
        if attention_mask is None:  # transformers 5's generate drops an all-ones mask
            attention_mask = torch.ones(input_ids.shape, dtype=torch.long, device=input_ids.device)
        if point_clouds.shape[0] != input_ids.shape[0]:
            raise ValueError(
                f"point_clouds holds {point_clouds.shape[0]} scenes for a batch of {input_ids.shape[0]} prompts"
            )
        features = [
            self.forward_point_cloud(point_clouds[i], inputs_embeds.device, inputs_embeds.dtype)
            for i in range(point_clouds.shape[0])
        ]
        return self._insert_point_tokens(input_ids, inputs_embeds, attention_mask, features)

    @staticmethod
    def _decoder_kwargs(attention_mask, position_ids, inputs_embeds, use_cache, past_key_values, cache_position,
                        output_attentions, output_hidden_states) -> Dict[str, Any]:
        """The decoder's arguments under the installed transformers' names (cache, cache_position, return_dict)."""
        decoder_kwargs: Dict[str, Any] = {
            "input_ids": None,
            "attention_mask": attention_mask,
            "position_ids": position_ids,
            "inputs_embeds": inputs_embeds,
            "use_cache": use_cache,
            _CACHE_KW: past_key_values,
        }
        if "cache_position" in _DECODER_PARAMS:
            decoder_kwargs["cache_position"] = cache_position
        if "return_dict" in _DECODER_PARAMS:
            decoder_kwargs["return_dict"] = True
        for name, value in (("output_attentions", output_attentions), ("output_hidden_states", output_hidden_states)):
            if value is not None:
                decoder_kwargs[name] = value
        return decoder_kwargs

    def _insert_point_tokens(
        self,
        input_ids: torch.Tensor,
        inputs_embeds: torch.Tensor,
        attention_mask: torch.Tensor,
        features: List[torch.Tensor],
    ) -> Tuple[torch.Tensor, torch.Tensor, List[Tuple[int, int, int, int]]]:
        """Replace each prompt's point span by its point tokens; right-pad to the longest sample."""
        start_id, end_id = self.config.point_start_token_id, self.config.point_end_token_id
        embeds, masks, spans = [], [], []
        for ids, emb, mask, feat in zip(input_ids, inputs_embeds, attention_mask, features):
            n_start = int((ids == start_id).sum())
            n_end = int((ids == end_id).sum())
            if n_start != 1 or n_end != 1:
                raise ValueError(
                    f"each prompt needs exactly one point-start and one point-end token, got {n_start} and {n_end}"
                )
            start = int((ids == start_id).nonzero()[0, 0])
            end = int((ids == end_id).nonzero()[0, 0])
            feat = feat.to(emb.device)
            embeds.append(torch.cat([emb[: start + 1], feat, emb[end:]], dim=0))
            masks.append(
                torch.cat([mask[: start + 1], torch.ones(feat.shape[0], dtype=mask.dtype, device=mask.device), mask[end:]])
            )
            spans.append((start, feat.shape[0], end, ids.shape[0]))
        longest = max(e.shape[0] for e in embeds)
        for i, (emb, mask) in enumerate(zip(embeds, masks)):
            pad = longest - emb.shape[0]
            if pad:
                embeds[i] = torch.cat([emb, emb[-1:].expand(pad, -1)], dim=0)
                masks[i] = F.pad(mask, (0, pad), value=0)
        return torch.stack(embeds), torch.stack(masks), spans

    @staticmethod
    def _expand_labels(labels: torch.Tensor, spans: List[Tuple[int, int, int, int]], length: int) -> torch.Tensor:
        out = []
        for lab, (start, n_tokens, end, _) in zip(labels, spans):
            new = torch.cat(
                [lab[: start + 1], torch.full((n_tokens,), IGNORE_INDEX, dtype=lab.dtype, device=lab.device), lab[end:]]
            )
            out.append(F.pad(new, (0, length - new.shape[0]), value=IGNORE_INDEX))
        return torch.stack(out)

    def _causal_lm_loss(
        self, logits: torch.Tensor, labels: torch.Tensor, num_items_in_batch: Optional[torch.Tensor]
    ) -> torch.Tensor:
        """Next-token cross entropy in float32; a sum over ``num_items_in_batch`` when the Trainer gives it."""
        shift_logits = logits[:, :-1, :].float().reshape(-1, logits.shape[-1])
        shift_labels = labels[:, 1:].reshape(-1).to(shift_logits.device)
        if num_items_in_batch is None:
            return F.cross_entropy(shift_logits, shift_labels, ignore_index=IGNORE_INDEX)
        total = F.cross_entropy(shift_logits, shift_labels, ignore_index=IGNORE_INDEX, reduction="sum")
        if isinstance(num_items_in_batch, torch.Tensor):
            num_items_in_batch = num_items_in_batch.to(total.device)
        return total / num_items_in_batch

    # ------------------------------------------------------------------------------------------ generation
    def prepare_inputs_for_generation(
        self,
        input_ids: torch.LongTensor,
        past_key_values: Any = None,
        attention_mask: Optional[torch.Tensor] = None,
        inputs_embeds: Optional[torch.FloatTensor] = None,
        cache: Any = None,
        **kwargs: Any,
    ) -> Dict[str, Any]:
        """Forward ``point_clouds`` on prefill; on decode steps feed the last token with a mask over the cache.

        ``cache_position`` / ``position_ids`` from ``generate`` are not forwarded: they count the prompt before the
        point tokens were inserted, so the decoder derives positions from the cache length instead.
        """
        cache_key = "cache" if cache is not None else "past_key_values"
        past_key_values = cache if cache is not None else past_key_values
        past_length = _cache_length(past_key_values)
        if past_length == 0:
            self._point_spans = None  # a new prompt: the prefill forward records its point spans again
        else:
            input_ids = input_ids[:, -1:]
            if attention_mask is not None and self._point_spans is not None:
                attention_mask = self._decode_mask(attention_mask, past_length + 1)
        model_inputs: Dict[str, Any] = {
            "input_ids": input_ids,
            cache_key: past_key_values,
            "use_cache": kwargs.get("use_cache"),
            "attention_mask": attention_mask,
            "point_clouds": kwargs.get("point_clouds"),
        }
        if "logits_to_keep" in kwargs:
            model_inputs["logits_to_keep"] = kwargs["logits_to_keep"]
        return model_inputs

    def _decode_mask(self, attention_mask: torch.Tensor, total: int) -> torch.Tensor:
        """Rebuild the 2D mask over [prompt with point tokens inserted, right padding, new tokens]."""
        if attention_mask.shape[1] == total:
            return attention_mask
        spans = self._point_spans
        padded_len = max(start + 1 + n + (plen - end) for start, n, end, plen in spans)
        rows = []
        for mask, (start, n, end, plen) in zip(attention_mask, spans):
            length = start + 1 + n + (plen - end)
            rows.append(
                torch.cat(
                    [
                        mask[: start + 1],
                        mask.new_ones(n),
                        mask[end:plen],
                        mask.new_zeros(padded_len - length),
                        mask[plen:],
                    ]
                )
            )
        mask = torch.stack(rows)
        if mask.shape[1] != total:
            raise RuntimeError(
                f"decode-step attention mask has {mask.shape[1]} columns for a cache of {total} positions; "
                "was generate() called with a different batch than the prefill?"
            )
        return mask


def _cache_length(past_key_values: Any) -> int:
    if past_key_values is None:
        return 0
    if hasattr(past_key_values, "get_seq_length"):
        return int(past_key_values.get_seq_length())
    if isinstance(past_key_values, (tuple, list)) and past_key_values:
        return int(past_key_values[0][0].shape[-2])
    return 0

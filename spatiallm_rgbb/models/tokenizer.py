"""A small offline tokenizer for SpatialLM's layout language (no hub download).

A byte-level BPE ``transformers`` fast tokenizer trained in well under a second on the layout language itself:
digits are always single tokens (as in Qwen2's tokenizer), the ChatML special tokens and SpatialLM's point tokens
``<|point_start|>``, ``<|point_pad|>``, ``<|point_end|>`` are atomic, and the chat template is Qwen2's ChatML form,
so prompts are built exactly as SpatialLM builds them with ``apply_chat_template``.
"""

from __future__ import annotations

from typing import Iterable, Sequence

from transformers import PreTrainedTokenizerFast

POINT_START, POINT_PAD, POINT_END = "<|point_start|>", "<|point_pad|>", "<|point_end|>"
SPECIAL_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>", POINT_START, POINT_PAD, POINT_END)

CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{{ '<|im_start|>' + message['role'] + '\n' + message['content'] + '<|im_end|>' + '\n' }}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}"
)

# The SpatialLM task prompts (inference.py's DETECT_TYPE_PROMPT) and the code template the prompt carries.
DETECT_TYPE_PROMPT = {
    "all": "Detect walls, doors, windows, boxes.",
    "arch": "Detect walls, doors, windows.",
    "object": "Detect boxes.",
}

_CORPUS_WORDS = (
    "wall door window bbox Wall Door Window Bbox class position_x position_y position_z angle_z scale_x scale_y "
    "scale_z ax ay az bx by bz height thickness wall_id int str dataclass You are a helpful assistant. "
    "The reference code is as followed: system user assistant "
    "sofa chair dining_chair bar_chair stool bed pillow wardrobe nightstand tv_cabinet wine_cabinet bathroom_cabinet "
    "shoe_cabinet entrance_cabinet decorative_cabinet washing_cabinet wall_cabinet sideboard cupboard coffee_table "
    "dining_table side_table dressing_table desk integrated_stove gas_stove range_hood micro-wave_oven sink stove "
    "refrigerator hand_sink shower shower_room toilet tub illumination chandelier floor-standing_lamp wall_decoration "
    "painting curtain carpet plants potted_bonsai tv computer air_conditioner washing_machine clothes_rack mirror "
    "bookcase cushion bar tissue fireplace cabinet table shelf lamp kitchen_cabinet dishwasher oven"
)


def _corpus(extra_texts: Iterable[str]) -> list:
    lines = [_CORPUS_WORDS]
    lines += list(DETECT_TYPE_PROMPT.values())
    lines += [f"wall_{i}=Wall({i},{i + 1},0,{i + 2},{i + 3},0,{i + 4},{i + 5})" for i in range(50)]
    lines += [f"door_{i}=Door(wall_{i},{i},{i},{i},{i},{i})" for i in range(20)]
    lines += [f"window_{i}=Window(wall_{i},{i},{i},{i},{i},{i})" for i in range(20)]
    lines += [f"bbox_{i}=Bbox(sofa,{i},{i},{i},{i},{i},{i},{i})" for i in range(50)]
    lines += list(extra_texts)
    return lines


def build_layout_tokenizer(extra_texts: Sequence[str] = (), vocab_size: int = 600) -> PreTrainedTokenizerFast:
    """Train the offline layout-language tokenizer.

    Args:
        extra_texts: more text to learn merges from (e.g. the training layouts and the code template).
        vocab_size: BPE vocabulary size (byte alphabet and special tokens included).

    Returns:
        A ``PreTrainedTokenizerFast`` with the point tokens, ChatML chat template, ``eos_token`` ``<|im_end|>``
        and ``pad_token`` ``<|endoftext|>``.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE(unk_token=None))
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Digits(individual_digits=True), pre_tokenizers.ByteLevel(add_prefix_space=False)]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_corpus(extra_texts), trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token=None,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=[t for t in SPECIAL_TOKENS if t not in ("<|endoftext|>", "<|im_end|>")],
        model_input_names=["input_ids", "attention_mask"],
    )
    fast.chat_template = CHAT_TEMPLATE
    fast.padding_side = "right"
    return fast


def point_token_ids(tokenizer: PreTrainedTokenizerFast) -> dict:
    """The ids SpatialLM's config carries: ``point_start_token_id``, ``point_end_token_id``, ``point_token_id``."""
    ids = {
        "point_start_token_id": tokenizer.convert_tokens_to_ids(POINT_START),
        "point_end_token_id": tokenizer.convert_tokens_to_ids(POINT_END),
        "point_token_id": tokenizer.convert_tokens_to_ids(POINT_PAD),
    }
    missing = [k for k, v in ids.items() if v is None or v == tokenizer.unk_token_id]
    if missing:
        raise ValueError(f"tokenizer lacks the point tokens {missing}: add {POINT_START}, {POINT_PAD}, {POINT_END}")
    return ids


def build_prompt(
    tokenizer: PreTrainedTokenizerFast,
    detect_type: str = "all",
    categories: Sequence[str] = (),
    code_template: str = "",
    system_prompt: bool = True,
) -> str:
    """The user message SpatialLM builds: point span, task prompt, reference code; as chat text.

    Returns the rendered chat (with the generation prompt), ready for ``tokenizer(text)``.
    """
    if detect_type not in DETECT_TYPE_PROMPT:
        raise ValueError(f"detect_type must be one of {sorted(DETECT_TYPE_PROMPT)}, got {detect_type!r}")
    task = DETECT_TYPE_PROMPT[detect_type]
    if detect_type != "arch" and categories:
        task = task.replace("boxes", ", ".join(categories))
    content = f"{POINT_START}{POINT_PAD}{POINT_END}{task} The reference code is as followed: {code_template}"
    conversation = [{"role": "user", "content": content}]
    if system_prompt:
        conversation.insert(0, {"role": "system", "content": "You are a helpful assistant."})
    return tokenizer.apply_chat_template(conversation, add_generation_prompt=True, tokenize=False)

from inclet.encoder.core import prompts


def test_generation_prompt_carries_the_instruction_and_format():
    text = prompts.generation_prompt("Push the red ball behind the blue ball")
    assert "The task is: Push the red ball behind the blue ball\n" in text
    assert "Initial state: [your imagined initial state]\nTerminal state: [your imagined terminal state]." in text
    assert text.endswith("Please provide only one example in your response.")


def test_parse_plain_demo():
    demo = prompts.parse_demo("Initial state: The red ball is in front.\nTerminal state: The red ball is behind.\n")
    assert demo == prompts.DemoText("The red ball is in front.", "The red ball is behind.", parsed=True)


def test_parse_markdown_and_multiline_demo():
    completion = "**Initial State:**\nThe lights are off\nand the room is dark.\n\n**Terminal State:** The lights on."
    demo = prompts.parse_demo(completion)
    assert demo is not None
    assert demo.initial == "The lights are off and the room is dark."
    assert demo.terminal == "The lights on."


def test_parse_rejects_incomplete_or_placeholder_demos():
    assert prompts.parse_demo("Initial state: the ball is left.") is None
    assert prompts.parse_demo("Terminal state: done") is None
    assert prompts.parse_demo("Initial state: \nTerminal state: on") is None
    assert prompts.parse_demo("Initial state: [your imagined initial state]\nTerminal state: on") is None


def test_arrows_inside_states_cannot_break_the_format():
    demo = prompts.parse_demo("Initial state: a->b\nTerminal state: c -> d")
    assert demo is not None and "->" not in demo.initial + demo.terminal


def test_guide_keeps_samples_to_the_two_line_format():
    guide = prompts.DemoGuide(max_line_tokens=24)
    assert guide("Initial state: the lights are off", 5) is False
    assert guide("Initial state:\n", 1) is False  # content may start on the next line
    assert guide("Initial state: off\n", 2) == "Terminal state:"
    assert guide("Initial state: off\nTerminal state: on", 1) is False
    assert guide("Initial state: off\nTerminal state:\n", 1) is False
    assert guide("Initial state: off\nTerminal state: on\n", 2) is True


def test_guide_cuts_a_state_at_its_token_cap():
    guide = prompts.DemoGuide(max_line_tokens=8)
    runaway = "Initial state: " + "and then " * 4
    assert guide(runaway, 7) is False
    assert guide(runaway, 8) == "\nTerminal state:"
    assert prompts.parse_demo(runaway + "\nTerminal state: done\n") is not None
    assert guide(runaway + "\nTerminal state: the end of the long", 7) is False
    assert guide(runaway + "\nTerminal state: the end of the long", 8) is True


def test_fallback_demo_splits_raw_text_and_is_marked_unparsed():
    demo = prompts.fallback_demo("Initial state: The oven is off. Then it is on\nsomehow.")
    assert demo == prompts.DemoText("The oven is off.", "Then it is on somehow.", parsed=False)
    single = prompts.fallback_demo("garbage")
    assert single.initial == single.terminal == "garbage" and not single.parsed


def test_extraction_text_puts_the_task_first_and_marks_each_arrow():
    demos = [prompts.DemoText("off", "on", True), prompts.DemoText("dark room.", "bright room.", True)]
    extraction = prompts.extraction_text("Turn on the lights", demos)
    assert extraction.text.startswith("There is a task: Turn on the lights. Based on the given examples")
    assert extraction.text.endswith("\noff-> on\ndark room.-> bright room.")
    for end in extraction.arrow_ends:
        assert extraction.text[end - 2 : end] == "->"
    assert len(extraction.arrow_ends) == 2


def test_prompt_styles_keep_the_paper_prompt_as_a3():
    assert prompts.generation_prompt("Open the door", "a3") == prompts.generation_prompt("Open the door")
    objects = prompts.generation_prompt("Open the door", "a3-objects")
    assert "objects named in the task" in objects and objects.endswith(
        "Please provide only one example in your response."
    )
    assert prompts.EXAMPLE[1] in prompts.generation_prompt("Open the door", "a3-example")
    assert prompts.response_prefix("Open the door", "a3") == prompts.RESPONSE_PREFIX
    assert prompts.response_prefix("Open the door", "a3-restate") == "Task: Open the door\nInitial state:"
    for style in prompts.GENERATION_PROMPTS:
        prompt = prompts.generation_prompt("Open the door", style)
        assert prompt.startswith(prompts.generation_head(style)) and "The task is: Open the door\n" in prompt


def test_a_restated_answer_parses_and_is_guided():
    answer = "Task: Open the door\nInitial state: The door is closed.\n"
    assert prompts.DemoGuide()(answer, 6) == "Terminal state:"
    demo = prompts.parse_demo(answer + "Terminal state: The door is open.\n")
    assert demo == prompts.DemoText("The door is closed.", "The door is open.", parsed=True)


def test_on_topic_needs_a_task_word_the_example_does_not_give():
    assert prompts.task_words("Could you please turn on the lights?") == {"turn", "ligh"}
    lamp = prompts.DemoText("The light is off.", "The lights are on.", True)
    assert prompts.mentions_task(lamp, "Please turn on the lights")
    assert not prompts.mentions_task(prompts.DemoText("A cat.", "A dog.", True), "Please turn on the lights")
    copied = prompts.DemoText(prompts.EXAMPLE[1], prompts.EXAMPLE[2], True)
    assert not prompts.mentions_task(copied, "Open the top cabinet")  # 'top' came from the example


def test_fallback_keeps_the_states_of_an_off_topic_sample():
    assert prompts.fallback_demo("Task: x\nInitial state: a cat.\nTerminal state: a dog.\n") == prompts.DemoText(
        "a cat.", "a dog.", parsed=False
    )
    assert prompts.fallback_demo("Rambling. More rambling.") == prompts.DemoText("Rambling.", "More rambling.", False)


def test_extraction_text_gives_each_terminal_span():
    demos = [prompts.DemoText("off", "on", True), prompts.DemoText("dark", "bright room", True)]
    extraction = prompts.extraction_text("Turn on the lights", demos)
    spans = [extraction.text[a:b] for a, b in extraction.terminal_spans]
    assert spans == [" on", " bright room"]
    assert [a for a, _ in extraction.terminal_spans] == extraction.arrow_ends

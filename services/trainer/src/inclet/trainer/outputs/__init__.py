"""What a run leaves for people: its report and learning curve, and rendered episodes of its policy."""

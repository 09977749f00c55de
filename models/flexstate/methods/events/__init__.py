"""The still-scene readers (method ``events``): the fold events and the folded shape."""

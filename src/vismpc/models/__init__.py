"""World models: one file per model family, each implementing vismpc.control.WorldModel."""

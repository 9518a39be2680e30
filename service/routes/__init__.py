"""HTTP routes: validate, call one service function, shape the answer."""

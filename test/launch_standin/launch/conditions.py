"""Stand-in of launch.conditions."""


class IfCondition:
    def __init__(self, predicate_expression):
        self.predicate_expression = predicate_expression

"""The federation under runtimes that push tasks to sites: the server's driver
(``server``), the site's answer to a task (``site``), and the task encoding (``tasks``)."""

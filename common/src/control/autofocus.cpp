// autofocus.cpp
